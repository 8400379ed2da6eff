"""The quickstart notebook runs end to end (at tiny sizes) and produces what it promises."""

import os
import sys
from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


def test_quickstart_notebook_executes(tmp_path, monkeypatch):
    monkeypatch.setenv("CAML_QUICKSTART", "tiny")
    monkeypatch.setenv("CAML_QUICKSTART_DIR", str(tmp_path / "out"))
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    # ipykernel's "python3" kernel runs `python` from PATH: make that this interpreter
    monkeypatch.setenv("PATH", os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")]))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    out = tmp_path / "out"
    assert (out / "caml-run" / "student.pt").exists() and (out / "caml-run" / "teacher.pt").exists()
    assert (out / "quickstart.rrd").stat().st_size > 0
    texts = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "ground,aerial  mIoU" in texts and "ground         mIoU" in texts
    images = [o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) >= 2  # the data preview and the overlay strip

"""The quickstart notebook runs end to end (at tiny sizes) and produces what it promises."""

import base64
import json
import os
import sys
from pathlib import Path

import cv2
import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient
from viz_world import read_rrd

from caml_seg.data import DatasetReader
from caml_seg.models import load_checkpoint

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


@pytest.mark.slow
def test_quickstart_notebook_executes(tmp_path, monkeypatch):
    monkeypatch.setenv("CAML_QUICKSTART", "tiny")
    monkeypatch.setenv("CAML_QUICKSTART_DIR", str(tmp_path / "out"))
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    # ipykernel's "python3" kernel runs `python` from PATH: make that this interpreter
    monkeypatch.setenv("PATH", os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")]))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    out = tmp_path / "out"
    # the dataset it generated (tiny: 2 sequences of 6 frames at 64²), read back by the reader
    reader = DatasetReader(out / "indoor")
    assert [len(reader.frames(s)) for s in reader.sequences] == [6, 6]
    # the run: a CAML student on the small real encoder, both stages one epoch, loadable afresh
    model, info = load_checkpoint(out / "caml-run")
    assert (info["variant"], info["stage"], info["size"]) == ("caml", "student", 64)
    assert info["build"]["encoder"] == "tu-lcnet_035"
    assert (out / "caml-run" / "teacher.pt").is_file()
    lines = [json.loads(x) for x in (out / "caml-run" / "metrics.jsonl").read_text().splitlines()]
    assert [(x["stage"], x["epoch"]) for x in lines] == [("teacher", 1), ("student", 1)]
    # what it prints are the figures of the eval.json files it wrote
    texts = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    for agents, name in (("ground,aerial", "ground+aerial"), ("ground", "ground")):
        r = json.loads((out / f"eval-{name}.json").read_text())
        assert r["agents"] == agents.split(",")
        assert f"{agents:14s} mIoU {100 * r['miou']:.1f}%   aAcc {100 * r['aacc']:.1f}%" in texts
    # the recording, read back with rerun's reader: three frames, each with the model's prediction
    rows = read_rrd(out / "quickstart.rrd")
    for entity in ("/ground/rgb", "/aerial/rgb", "/ground/pred/caml-run"):
        assert [r["frame"] for r in rows[entity]] == [0, 1, 2], (entity, sorted(rows))
    # two figures: the data preview (four panels, decoded by OpenCV) and the first strip, byte for byte
    images = [base64.b64decode(o["data"]["image/png"]) for c in nb.cells for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert len(images) == 2
    preview = cv2.imdecode(np.frombuffer(images[0], np.uint8), cv2.IMREAD_COLOR)
    assert preview.shape[1] > 3 * preview.shape[0]  # one row of four panels
    strips = sorted((out / "strips").rglob("*.png"))
    assert len(strips) == 3 and images[1] == strips[0].read_bytes()

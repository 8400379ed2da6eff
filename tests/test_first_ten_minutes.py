"""What a newcomer types first: generate → train → eval → predict → view, each with its default
options, in a fresh folder. Only the sizes are made small (--frames, --size, epochs=, size=) and the
model: both tests train on the small real encoder tu-lcnet_035, since what they check (the folders,
the split, what each command prints and writes) does not depend on the model; everything else is
the commands' defaults. ``generate`` runs as a process of its own, the way a shell runs it (it does
not import torch: a second of CPU); the others run in the test's process, in that folder, with what
they print to stdout and stderr read back: a fresh interpreter would spend about 6 s of CPU
importing torch, torchvision and smp for each."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml
from rerun.chunk import RrdReader

from caml_seg.data.check import check_dataset
from caml_seg.data.torch_dataset import SegmentationDataset
from sim_worlds.classes import CLASSES, class_ids_of

REPO = Path(__file__).resolve().parents[1]
TRAIN_SMALL = ["epochs=1", "size=64", "progress=false"]


def caml_seg(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """``caml-seg ARGS`` in ``cwd``: generate in a process of its own, the other commands in this one."""
    if args[0] == "generate":
        env = {**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        r = subprocess.run([sys.executable, "-m", "caml_seg", *args], cwd=cwd, env=env, capture_output=True,
                           text=True, timeout=600)
    else:
        r = _in_this_process(cwd, args)
    assert r.returncode == 0, f"caml-seg {' '.join(args)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    assert "Traceback" not in r.stderr
    return r


def _in_this_process(cwd: Path, args) -> subprocess.CompletedProcess:
    import pytest
    import torch

    from caml_seg.cli import main

    threads = torch.get_num_threads()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err, \
            contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)  # and back to this process's folder at the end
        try:
            code = main(list(args))
        finally:
            torch.set_num_threads(threads)  # a run's threads= setting is for its own process
        out.seek(0), err.seek(0)
        return subprocess.CompletedProcess(["caml-seg", *args], code, out.read(), err.read())


def table_rows(text: str) -> dict[str, tuple[str, str]]:
    """Class rows of the printed per-class table: name → (IoU, Acc) as printed."""
    rows = {}
    for line in text.splitlines():
        if "aAcc" in line:
            break  # the summary table follows
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == 3 and cells[0] != "Class":
            rows[cells[0]] = (cells[1], cells[2])
    return rows


def printed_miou(text: str) -> float:
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if "|   mIoU |" in ln)
    return float(lines[i + 2].strip("|").split("|")[1])


def images_logged(rrd: Path) -> dict[str, int]:
    """entity path → number of images logged to it (rows with an image buffer; a Clear is not
    one), read back with rerun's own reader."""
    counts: dict[str, int] = {}
    for chunk in RrdReader(rrd).stream():
        rb = chunk.to_record_batch()
        for field, col in zip(rb.schema, rb.columns, strict=True):
            if field.name.endswith(":buffer"):
                name = chunk.entity_path.lstrip("/")
                counts[name] = counts.get(name, 0) + sum(v is not None for v in col.to_pylist())
    return counts


def test_the_default_chain_on_a_fresh_folder(tmp_path):
    indoor = {c["name"] for c in CLASSES if c["id"] in class_ids_of("indoor")}

    # generate: default world, sequences, seed; only the frames and their size are small
    caml_seg(tmp_path, "generate", "--frames", "3", "--size", "64", "--out", "d", "--no-progress")
    data = tmp_path / "d"
    assert check_dataset(data) == []  # the format's own validator
    info = json.loads((data / "dataset.json").read_text())
    assert info["sequences"] == [f"seq_{i:03d}" for i in range(20)] and info["meta"]["world"] == "indoor"
    assert [len((data / s / "frames.jsonl").read_text().splitlines()) for s in info["sequences"]] == [3] * 20
    labelled = {s: len(list((data / s / "ground" / "label").glob("*.png"))) for s in info["sequences"]}
    assert all(n > 0 for n in labelled.values())
    val = [f"seq_{i:03d}" for i in range(16, 20)]  # ceil(0.2 · 20) = 4: the last four validate
    val_labelled = sum(labelled[s] for s in val)

    # train: no --out, so the run goes under runs/ in this folder
    r = caml_seg(tmp_path, "train", "--variant", "fcn", "--data", "d", *TRAIN_SMALL, "encoder=tu-lcnet_035")
    (run,) = (tmp_path / "runs").iterdir()
    assert re.search(rf"run folder: {re.escape(str(Path('runs') / run.name))}$", r.stdout.strip())
    split = yaml.safe_load((run / "config.yaml").read_text())["run"]["split"]
    assert split == {"by": "sequence", "train": info["sequences"][:16], "val": val}
    trained = json.loads((run / "eval.json").read_text())
    assert len(trained["iou"]) == len(CLASSES)  # the JSON keeps every class, null where undefined
    rows = table_rows(r.stdout)
    # rows: the indoor classes, plus (marked *) any other class the model predicts
    assert indoor <= set(rows)
    for name in set(rows) - indoor:
        assert name.endswith(" *") and trained["iou"][[c["name"] for c in CLASSES].index(name[:-2])] is not None
    assert "nan" not in r.stdout
    defined = [v for v in trained["iou"] if v is not None]
    assert math.isclose(printed_miou(r.stdout), round(100 * sum(defined) / len(defined), 2), abs_tol=0.006)

    # eval: with no --data it scores the validation frames of the dataset the run trained on
    r = caml_seg(tmp_path, "eval", str(run.relative_to(tmp_path)), "--quiet")
    ev = json.loads((run / "eval.json").read_text())
    assert ev["split"] == "val" and ev["sequences"] == val and ev["frames"] == val_labelled
    assert (tmp_path / ev["data"]).resolve() == data.resolve()
    assert math.isclose(ev["miou"], trained["miou"], rel_tol=1e-9)  # the number train printed at its end
    assert table_rows(r.stdout) == rows

    # predict: with no --data, --sequences or --rerun, a recording in the run folder of the validation
    # sequences: a prediction for every frame with a ground image, the label wherever there is one;
    # its mIoU over those frames is the one eval gave
    r = caml_seg(tmp_path, "predict", str(run.relative_to(tmp_path)), "--quiet")
    counts = images_logged(run / "predict.rrd")
    images = sum(len(list(data.glob(f"{s}/ground/rgb/*.png"))) for s in val)
    assert counts[f"ground/pred/{run.name}"] == images and counts["ground/label"] == val_labelled
    assert f"{run.name}: mIoU {100 * ev['miou']:.2f}% over {val_labelled} labelled frame(s)" in r.stdout
    assert "rerun " in r.stderr

    # view: with no --rerun, DATASET-NAME.rrd in this folder
    caml_seg(tmp_path, "view", "d", "--quiet")
    counts = images_logged(tmp_path / "d.rrd")
    assert counts["ground/label"] == sum(labelled.values()) and counts["aerial/rgb"] > 0


def test_a_single_sequence_trains_with_a_contiguous_tail_held_out(tmp_path):
    """A newcomer's one-sequence dataset: generate --sequences 1, then train with no split settings."""
    caml_seg(tmp_path, "generate", "--frames", "6", "--size", "64", "--sequences", "1", "--out", "d", "--no-progress")
    # a small real encoder (ResNet-18's checkpoints are 220 MB): the split does not depend on the model
    r = caml_seg(tmp_path, "train", "--variant", "fcn", "--data", "d", "--out", "run", *TRAIN_SMALL, "encoder=tu-lcnet_035")
    assert "warning" in r.stderr and "optimistic" in r.stderr
    split = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["run"]["split"]
    # ceil(0.2 · 6) = 2 frames held out: the last two
    assert split == {"by": "frames", "train": ["seq_000[:4]"], "val": ["seq_000[4:]"]}
    train = SegmentationDataset(tmp_path / "d", sequences=split["train"], size=32)
    val = SegmentationDataset(tmp_path / "d", sequences=split["val"], size=32)
    assert [f["index"] for _, f in train.items] == [0, 1, 2, 3]
    assert [f["index"] for _, f in val.items] == [4, 5]
    r = caml_seg(tmp_path, "eval", "run", "--quiet")
    ev = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert ev["frames"] == 2 and ev["sequences"] == ["seq_000[4:]"]


def test_split_of_one_sequence_by_hand():
    import pytest

    from caml_seg.core.errors import UsageError
    from caml_seg.data.splits import split_sequences
    from caml_seg.training.config import resolve_config

    cfg = resolve_config("default", None, {"variant": "fcn"})
    # 24 frames, val_fraction 0.2: ceil(4.8) = 5 held out, frames 19..23
    assert split_sequences(["s"], cfg.data, lambda s: range(24)).to_record() == \
        {"by": "frames", "train": ["s[:19]"], "val": ["s[19:]"]}
    # the cut is a frame index, whatever the gaps between indices: 5 frames → 1 held out, index 8
    assert split_sequences(["s"], cfg.data, lambda s: [8, 0, 4, 2, 6]).to_record()["val"] == ["s[8:]"]
    with pytest.raises(UsageError, match="nothing to hold out"):
        split_sequences(["s"], cfg.data, lambda s: [0])
    # several sequences: by sequence, as before (the last validates)
    assert split_sequences(["a", "b", "c"], cfg.data, lambda s: range(9)).to_record() == {"by": "sequence", "train": ["a", "b"],
                                                                         "val": ["c"]}
    # a part of a sequence named for validation: the rest of it trains, nothing twice
    cfg = resolve_config("default", None, {"variant": "fcn"}, ["val_sequences=s[10:20]"])
    assert split_sequences(["s", "t"], cfg.data).to_record()["train"] == ["s[:10]", "s[20:]", "t"]
    cfg = resolve_config("default", None, {"variant": "fcn"}, ["train_sequences=s[:30]"])
    assert split_sequences(["s"], cfg.data).to_record() == {"by": "sequence", "train": ["s[:30]"], "val": ["s[30:]"]}

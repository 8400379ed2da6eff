"""Bad input is an error naming the file or key, exit 2, no traceback, in train, eval and predict;
``--skip-bad`` turns bad frames into counted skips; files from elsewhere are never unpickled.

Each case copies the tiny two-robot world and breaks one thing on purpose (early in the first
sequence, so that a run meets it at once). Models for eval and predict are built, not trained:
what is tested is how the input is read, not what the model predicts.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import pytest
import torch

from caml_seg.cli import main
from caml_seg.models import build_model
from caml_seg.models.checkpoint import save_checkpoint

CLASSES = [{"id": 0, "name": "floor", "color": [128, 64, 128]}, {"id": 1, "name": "wall", "color": [102, 102, 156]},
           {"id": 2, "name": "box", "color": [250, 170, 30]}, {"id": 3, "name": "person", "color": [220, 20, 60]}]

SIZE = 32
TRAIN = ["epochs=1", f"size={SIZE}", "batch_size=4", "workers=0", "progress=false"]


def make_checkpoint(path: Path, variant: str, stage: str, classes=CLASSES) -> Path:
    """A checkpoint as training writes it, of an untrained model on the tiny encoder (fast, and
    100 kB instead of ResNet-18's 50-100 MB: what is refused or read is the file, not the model)."""
    torch.manual_seed(0)
    model = build_model(variant, stage, len(classes), decoder="fcn4s", encoder="tiny")
    save_checkpoint({"build": dict(model.build_args), "inputs": [list(x) for x in model.inputs],
                     "classes": classes, "size": SIZE, "epoch": 1, "epochs": 1, "val_miou": None,
                     "state_dict": model.state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpts")
    return {
        "caml": make_checkpoint(root / "caml.pt", "caml", "student"),
        "fcn": make_checkpoint(root / "fcn.pt", "fcn", "student"),
        "aml_teacher": make_checkpoint(root / "aml_teacher.pt", "aml", "teacher"),
    }


@pytest.fixture
def ds(tiny_dataset, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(tiny_dataset, dst)
    return dst


def run(capsys, *argv) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out + cap.err


def assert_error(rc: int, out: str, *expected: str) -> None:
    assert rc == 2, out
    assert "Traceback" not in out, out
    for text in expected:
        assert text in out, (text, out)


# --------------------------------------------------------------------------- ways to break a dataset


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:120])


def rewrite_png(path: Path, fn) -> None:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert cv2.imwrite(str(path), fn(img))


def edit_line(ds: Path, sequence: str, line: int, fn) -> None:
    f = ds / sequence / "frames.jsonl"
    lines = f.read_text().splitlines()
    obj = json.loads(lines[line])
    fn(obj)
    lines[line] = json.dumps(obj)  # NaN and Infinity as Python's json writes them
    f.write_text("\n".join(lines) + "\n")


def set_label(path: Path, value: int) -> None:
    def fn(img):
        img[10, 10] = value
        return img
    rewrite_png(path, fn)


def resize_to(side: int):
    return lambda img: cv2.resize(img, (side, side), interpolation=cv2.INTER_NEAREST)


def break_truncated(ds):
    truncate(ds / "seq_000/ground/rgb/000001.png")
    return "seq_000/ground/rgb/000001.png", "not a complete PNG file (truncated or not PNG)"


def break_corrupt(ds):
    p = ds / "seq_000/drone/rgb/000001.png"
    data = bytearray(p.read_bytes())
    data[40:-12] = b"\x07" * (len(data) - 52)  # header and IEND intact, the image data is noise
    p.write_bytes(bytes(data))
    return "seq_000/drone/rgb/000001.png", "not a readable PNG"


def break_size(ds):
    rewrite_png(ds / "seq_000/ground/label/000001.png", resize_to(48))
    return "seq_000/ground/label/000001.png", "size 48x48 differs from this frame's other images and its K (64x64)"


def break_size_vs_K(ds):
    for kind in ("rgb", "depth", "label"):  # consistent with each other, not with K
        rewrite_png(ds / f"seq_000/ground/{kind}/000001.png", resize_to(128))
    return "seq_000/ground/rgb/000001.png", "size 128x128 does not fit the frame's K"


def break_label(ds):
    set_label(ds / "seq_000/ground/label/000001.png", 9)
    return "seq_000/ground/label/000001.png", "label ids [9] are outside the class table (0..3, 255 = ignore)"


def break_nan_pose(ds):
    edit_line(ds, "seq_000", 1, lambda o: o["agents"]["drone"]["T_world_cam"][1].__setitem__(3, float("nan")))
    return "seq_000/frames.jsonl", "line 2: agent 'drone' 'T_world_cam' holds non-finite values"


def break_inf_K(ds):
    edit_line(ds, "seq_000", 1, lambda o: o["agents"]["ground"]["K"][0].__setitem__(0, float("inf")))
    return "seq_000/frames.jsonl", "line 2: agent 'ground' 'K' holds non-finite values"


def break_agent_gone(ds):
    for kind in ("rgb", "depth"):
        (ds / f"seq_000/drone/{kind}/000001.png").unlink()
    return "seq_000/drone/rgb/000001.png", "missing: agent 'drone' is listed at frame 1 of seq_000 but none"


BREAKS = [break_truncated, break_corrupt, break_size, break_size_vs_K, break_label, break_nan_pose, break_inf_K,
          break_agent_gone]


@pytest.mark.parametrize("breaker", BREAKS, ids=lambda f: f.__name__[6:])
def test_bad_data_is_a_clear_error_in_train_eval_and_predict(breaker, ds, ckpts, tmp_path, capsys):
    rel, why = breaker(ds)
    where = str(ds / rel)
    rc, out = run(capsys, "train", "--variant", "caml", "--data", ds, "--out", tmp_path / "run", *TRAIN)
    assert_error(rc, out, f"caml-seg train: error: {where}: {why}")
    rc, out = run(capsys, "eval", ckpts["caml"], "--data", ds, "--quiet", "--workers", "0",
                  "--json", tmp_path / "eval.json")
    assert_error(rc, out, f"caml-seg eval: error: {where}: {why}")
    assert not (tmp_path / "eval.json").exists()
    rc, out = run(capsys, "predict", ckpts["caml"], "--data", ds, "--quiet", "--strips", tmp_path / "strips")
    assert_error(rc, out, f"caml-seg predict: error: {where}: {why}")
    # check-data finds it too (a robot whose files are gone: by its folder)
    rc, out = run(capsys, "check-data", ds)
    assert rc == 2 and (rel if breaker is not break_agent_gone else "seq_000/drone: line 2") in out


def test_a_bad_frame_read_by_a_loader_worker_is_the_same_clear_error(ds, ckpts, tmp_path, capfd):
    """A DataLoader worker's exception reaches the main process as a RuntimeError holding a
    traceback; bad frames travel as data instead, so the message and exit code are the same. (Both
    commands run in this process, their worker a process forked from it; capfd reads what either
    wrote to the file descriptors, a traceback printed by the worker too.)"""
    rel, why = break_label(ds)
    cmds = {
        "eval": ["eval", ckpts["caml"], "--data", ds, "--quiet", "--workers", "1", "--json", tmp_path / "e.json"],
        "train": ["train", "--variant", "fcn", "--data", ds, "--out", tmp_path / "run", *TRAIN, "workers=1",
                  "cache_gb=0"],
    }
    threads = torch.get_num_threads()
    for name, argv in cmds.items():
        try:
            code = main([str(a) for a in argv])
        finally:
            torch.set_num_threads(threads)
        out, err = capfd.readouterr()
        assert code == 2, (name, out, err)
        assert "Traceback" not in err, err
        assert f"caml-seg {name}: error: {ds / rel}: {why}" in err
    assert not (tmp_path / "e.json").exists()


# --------------------------------------------------------------------------- --skip-bad


def break_three_frames(ds) -> list[str]:
    """A truncated PNG and a bad label in the train sequences, a NaN pose in the validation one;
    returns the files that the skip report should name."""
    truncate(ds / "seq_000/ground/rgb/000002.png")
    set_label(ds / "seq_001/ground/label/000005.png", 7)
    edit_line(ds, "seq_002", 3, lambda o: o["agents"]["ground"]["T_world_cam"][0].__setitem__(3, float("inf")))
    return ["seq_000/ground/rgb/000002.png", "seq_001/ground/label/000005.png", "seq_002/frames.jsonl"]


def assert_skip_report(out: str, command: str, files: list[str], root: Path) -> None:
    assert f"caml-seg {command}: skipped 3 frames with bad data (--skip-bad):" in out, out
    for f in files:
        assert f"  {root / f}: " in out, (f, out)


@pytest.mark.parametrize("workers", [0, 1])
def test_eval_skip_bad_counts_each_bad_frame_once(workers, ds, ckpts, tmp_path, capsys):
    files = break_three_frames(ds)
    target = tmp_path / "eval.json"
    argv = ["eval", ckpts["fcn"], "--data", ds, "--quiet", "--workers", workers, "--batch-size", "5", "--json", target]
    rc, out = run(capsys, *argv)
    assert_error(rc, out, "seq_002/frames.jsonl: line 4")  # without the flag the first bad input stops it
    rc, out = run(capsys, *argv, "--skip-bad")
    assert rc == 0, out
    assert_skip_report(out, "eval", files, ds)
    result = json.loads(target.read_text())
    assert result["frames"] == 24 - 3
    assert sorted(s["file"] for s in result["skipped"]) == [str(ds / f) for f in files]


def test_eval_matrix_skip_bad_leaves_the_same_frames_out_of_every_row(ds, ckpts, tmp_path, capsys):
    files = break_three_frames(ds)
    target = tmp_path / "matrix.json"
    argv = ["eval", ckpts["caml"], "--data", ds, "--quiet", "--matrix", "--json", target]
    rc, out = run(capsys, *argv)
    assert_error(rc, out, "seq_002/frames.jsonl: line 4")
    rc, out = run(capsys, *argv, "--skip-bad")
    assert rc == 0, out
    assert_skip_report(out, "eval", files, ds)
    result = json.loads(target.read_text())
    assert result["frames"] == 24 - 3 and len(result["rows"]) == 2
    assert sorted(s["file"] for s in result["skipped"]) == [str(ds / f) for f in files]


def test_predict_skip_bad_counts_and_leaves_the_bad_frames_out(ds, ckpts, tmp_path, capsys):
    files = break_three_frames(ds)
    strips = tmp_path / "strips"
    rc, out = run(capsys, "predict", ckpts["fcn"], "--data", ds, "--quiet", "--strips", strips, "--skip-bad")
    assert rc == 0, out
    assert_skip_report(out, "predict", files, ds)
    assert "over 21 labelled frame(s)" in out
    shown = sorted(p.name for p in strips.iterdir())
    assert len(shown) == 21 and "seq_000_000002.png" not in shown and "seq_002_000003.png" not in shown


@pytest.mark.parametrize("memory", [True, False], ids=["frame-cache", "png-workers"])
def test_train_skip_bad_counts_each_bad_frame_once(memory, ds, tmp_path, capsys):
    """Frames found bad while the FrameCache fills are dropped; without the cache, a worker meets
    them every epoch and they are still counted once."""
    files = break_three_frames(ds)
    machine = ["cache_gb=1", "workers=0"] if memory else ["cache_gb=0", "workers=1"]
    settings = [*TRAIN, "epochs=2", "encoder=tiny", *machine]  # about the skip report, not the model
    rc, out = run(capsys, "train", "--variant", "fcn", "--data", ds, "--out", tmp_path / "stop", *settings)
    assert_error(rc, out, str(ds / "seq_002/frames.jsonl"))
    rc, out = run(capsys, "train", "--variant", "fcn", "--data", ds, "--out", tmp_path / "run", "--skip-bad", *settings)
    assert rc == 0, out
    assert_skip_report(out, "train", files, ds)
    assert (tmp_path / "run" / "student.pt").is_file()


def test_eval_with_every_frame_skipped_or_none_labelled_is_an_error(ds, ckpts, tmp_path, capsys):
    """--skip-bad with nothing left to evaluate, and a dataset without a labelled ground frame: exit
    2 naming the dataset, no eval.json."""
    target = tmp_path / "eval.json"
    unlabelled = tmp_path / "unlabelled"
    shutil.copytree(ds, unlabelled)
    for label_dir in unlabelled.glob("seq_*/ground/label"):  # frames.jsonl lists no label: the files are it
        shutil.rmtree(label_dir)
    for p in ds.glob("seq_*/ground/rgb/*.png"):
        truncate(p)
    for extra in ([], ["--matrix"]):
        argv = ["eval", ckpts["fcn"], "--quiet", "--workers", "0", "--json", target, *extra]
        rc, out = run(capsys, *argv, "--data", ds, "--skip-bad")
        assert_error(rc, out, f"caml-seg eval: error: {ds}: every frame was skipped, nothing was evaluated",
                     "skipped 24 frames with bad data")
        rc, out = run(capsys, *argv, "--data", unlabelled)
        assert_error(rc, out, f"caml-seg eval: error: {unlabelled} has no labelled frames to evaluate on")
    assert not target.exists()


# --------------------------------------------------------------------------- checkpoints and configs


def test_checkpoint_of_another_class_table_or_variant(ds, ckpts, tmp_path, capsys):
    renamed = [dict(c, name=c["name"] + "_x") if c["id"] == 2 else c for c in CLASSES]
    other_names = make_checkpoint(tmp_path / "renamed.pt", "fcn", "student", renamed)
    five = CLASSES + [{"id": 4, "name": "tree", "color": [0, 255, 0]}]
    other_count = make_checkpoint(tmp_path / "five.pt", "fcn", "student", five)
    for ckpt, why in ((other_names, "was trained on another class table than"), (other_count, "predicts 5 classes")):
        rc, out = run(capsys, "eval", ckpt, "--data", ds, "--quiet", "--json", tmp_path / "e.json")
        assert_error(rc, out, f"caml-seg eval: error: {ckpt}: {why}")
        rc, out = run(capsys, "predict", ckpt, "--data", ds, "--quiet", "--strips", tmp_path / "s")
        assert_error(rc, out, f"caml-seg predict: error: {ckpt}: {why}")
    assert "2: 'box_x' vs 'box'" in run(capsys, "eval", other_names, "--data", ds, "--quiet")[1]
    # a teacher of another variant, stage or class table
    caml_teacher_5 = make_checkpoint(tmp_path / "caml_teacher5.pt", "caml", "teacher", five)
    caml_teacher_renamed = make_checkpoint(tmp_path / "caml_teacher_renamed.pt", "caml", "teacher", renamed)
    for teacher, why in ((ckpts["aml_teacher"], "is the aml teacher, not a caml teacher"),
                         (ckpts["caml"], "is the caml student, not a caml teacher"),
                         (caml_teacher_5, "predicts 5 classes"),
                         (caml_teacher_renamed, "was trained on another class table than")):
        rc, out = run(capsys, "train", "--variant", "caml", "--data", ds, "--teacher", teacher,
                      "--out", tmp_path / f"run-{teacher.stem}", *TRAIN)
        assert_error(rc, out, str(teacher), why)


class _RunsCode:
    """Unpickling this would create a folder: the proof that nothing was unpickled."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (self.marker,)


def test_checkpoint_holding_a_pickled_object_is_refused(ckpts, ds, tmp_path, capsys):
    marker = tmp_path / "unpickled"
    ckpt = torch.load(ckpts["fcn"], weights_only=True)
    evil = tmp_path / "evil.pt"
    torch.save({**ckpt, "note": _RunsCode(str(marker))}, evil)
    for argv in (["eval", evil, "--data", ds, "--quiet"],
                 ["predict", evil, "--data", ds, "--quiet", "--strips", tmp_path / "s"],
                 ["train", "--variant", "caml", "--data", ds, "--teacher", evil, "--out", tmp_path / "r", *TRAIN]):
        rc, out = run(capsys, *argv)
        assert_error(rc, out, f"{evil}: refused: it holds a pickled Python object")
    assert not marker.exists()


def test_malformed_checkpoints(ckpts, ds, tmp_path, capsys):
    ckpt = torch.load(ckpts["fcn"], weights_only=True)
    cases = {
        "truncated.pt": (ckpts["fcn"].read_bytes()[:4000], "cannot be read as a checkpoint: corrupt, truncated"),
        "no_state.pt": ({k: v for k, v in ckpt.items() if k != "state_dict"},
                        "checkpoint key 'state_dict' is missing or not a dict"),
        "no_build.pt": ({**ckpt, "build": None}, "checkpoint key 'build' is missing or not a dict"),
        "bad_variant.pt": ({**ckpt, "build": {**ckpt["build"], "variant": "unet"}},
                           "describes a model this caml-seg cannot build (unknown variant 'unet'"),
        "wrong_weights.pt": ({**ckpt, "build": {**ckpt["build"], "variant": "caml"}}, "weights do not fit"),
        "not_ours.pt": ({"weight": torch.zeros(2)}, "is not a caml-seg checkpoint"),
    }
    for name, (content, why) in cases.items():
        path = tmp_path / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            torch.save(content, path)
        rc, out = run(capsys, "eval", path, "--data", ds, "--quiet")
        assert_error(rc, out, f"caml-seg eval: error: {path}: {why}")


def test_unknown_or_unsafe_config(ds, tmp_path, capsys):
    common = ["train", "--variant", "fcn", "--data", ds, "--out", tmp_path / "run"]
    bad_key = tmp_path / "bad_key.yaml"
    bad_key.write_text("epochs: 1\nlearning_rate: 0.1\n")
    rc, out = run(capsys, *common, "--config", bad_key)
    assert_error(rc, out, f"unknown config key 'learning_rate' (from {bad_key})")
    rc, out = run(capsys, *common, "learning_rate=0.1")
    assert_error(rc, out, "unknown config key 'learning_rate' (from key=value)")
    marker = tmp_path / "yaml-ran"
    unsafe = tmp_path / "unsafe.yaml"
    unsafe.write_text(f"epochs: !!python/object/apply:os.mkdir [{str(marker)!r}]\n")
    rc, out = run(capsys, *common, "--config", unsafe)
    assert_error(rc, out, f"{unsafe}: is not valid YAML")
    assert not marker.exists()

"""``caml-seg train --resume`` after ``kill -9`` ends exactly where the uninterrupted run ends.

A run of ``caml-seg train`` is killed (SIGKILL, by tests/run_caml_seg.py --kill, a callback on
caml_seg.training.engine.Stage) in the middle of teacher epoch 2, resumed and killed in the middle
of student epoch 2, resumed and killed between the best and the last checkpoint of an epoch,
resumed and killed between the last checkpoint and its metrics line, and resumed to the end.
On CPU with a fixed seed its checkpoints (every tensor: weights, buffers, optimiser state),
metrics.jsonl (timing apart) and eval.json equal those of a run that was never interrupted. The
runs train at the default precision (bf16 autocast on a CPU that has it): a resumed run redoes the
same kernels on the same inputs, so it is exact in bf16 too.

Every run is a process of its own, forked from the test's process, which has torch imported already
(a fresh interpreter spends about 6 s of CPU importing torch, torchvision and smp before it trains a
step); each kill is a real SIGKILL of that process.
"""

from __future__ import annotations

import json
import multiprocessing
import signal

import pytest
import torch
import yaml

#: what differs between two identical runs: how long things took
TIMING = {"train_s", "val_s", "checkpoint_s", "frames_per_s"}
CHECKPOINTS = ("teacher.pt", "teacher_last.pt", "student.pt", "student_last.pt")
STEPS_PER_EPOCH = 4  # 16 training frames of the tiny world, batch 4


def _args(data, out, *extra):
    # checkpoint_every=1: the resumable checkpoint after every epoch, so that every kill point is
    # reached (by default it is written every checkpoint_minutes and after a stage's last epoch).
    # The tiny encoder (tiny_encoder.py): resuming is the same code whatever the model (on ResNet-18
    # these runs wrote 5 GB of checkpoints); at lr 0.01, since at ResNet-18's 0.001 the tiny
    # student never improves after epoch 1 and the kill between best and last is never reached
    return ["train", "--variant", "aml", "--data", str(data), "--out", str(out), "epochs=3", "size=32",
            "batch_size=4", "threads=1", "workers=0", "progress=false", "checkpoint_every=1", "encoder=tiny",
            "lr=0.01", *extra]


def _caml_seg(argv):
    import run_caml_seg  # tests/run_caml_seg.py: caml-seg with --kill, its callback in this process only

    raise SystemExit(run_caml_seg.main(argv))


def _run(args, kill=None):
    """caml-seg ``args`` in a forked process; with ``kill``, SIGKILLed when training reaches it."""
    proc = multiprocessing.get_context("fork").Process(target=_caml_seg,
                                                       args=([*(["--kill", kill] if kill else []), *args],))
    proc.start()
    proc.join(900)
    if proc.is_alive():
        proc.kill()
        proc.join()
        raise AssertionError(f"{kill or 'no kill'}: still running after 900 s")
    # a failed run's message and traceback are in this test's captured stderr
    assert proc.exitcode == (-signal.SIGKILL if kill else 0), (kill, proc.exitcode)


def _metrics(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def _epoch(path):
    return torch.load(path, map_location="cpu", weights_only=True, mmap=True)["epoch"]


def assert_same(a, b, where="", skip=TIMING):
    """``a == b`` recursively, tensors by torch.equal (dtype and every value), timing keys apart."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) - skip == set(b) - skip, (where, set(a) ^ set(b))
        for k in a:
            if k not in skip:
                assert_same(a[k], b[k], f"{where}/{k}", skip)
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]", skip)
    else:
        assert a == b, (where, a, b)


@pytest.fixture(scope="module")
def uninterrupted(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "uninterrupted"
    _run(_args(tiny_dataset, out))
    return out


def test_resume_after_kills_in_both_stages_equals_the_uninterrupted_run(uninterrupted, tiny_dataset, tmp_path):
    ref_lines = _metrics(uninterrupted)
    # an epoch in which the student improves writes student.pt before student_last.pt
    improving = [x["epoch"] for x in ref_lines if x["stage"] == "student" and x["best"] and x["epoch"] > 1]
    assert improving, "the reference student never improves after epoch 1: pick another kill point"
    out = tmp_path / "killed"
    args = _args(tiny_dataset, out)
    resume = ["train", "--out", str(out), "--resume"]

    # 1. kill -9 in the middle of teacher epoch 2
    _run(args, kill=f"teacher:step:{STEPS_PER_EPOCH + 2}")
    assert _epoch(out / "teacher_last.pt") == 1 and len(_metrics(out)) == 1
    # 2. resumed (teacher epochs 2-3), killed in the middle of student epoch 2
    _run(resume, kill=f"student:step:{STEPS_PER_EPOCH + 2}")
    assert _epoch(out / "student_last.pt") == 1
    assert [(x["stage"], x["epoch"]) for x in _metrics(out)] == [("teacher", 1), ("teacher", 2), ("teacher", 3),
                                                                  ("student", 1)]
    # 3. resumed, killed after an improving epoch's student.pt and before its student_last.pt
    e = improving[0]
    _run(resume, kill=f"student:epoch:{e}:before-last")
    assert _epoch(out / "student.pt") == e and _epoch(out / "student_last.pt") == e - 1
    # 4. resumed, killed after the last epoch's student_last.pt and before its metrics line
    _run(resume, kill="student:epoch:3:before-metrics")
    assert _epoch(out / "student_last.pt") == 3 and _metrics(out)[-1]["epoch"] == 2
    assert not (out / "eval.json").exists()
    # 5. resumed to the end, this time decoding PNGs in a DataLoader worker instead of reading the
    #    in-memory cache: how frames are loaded makes no difference either
    _run([*resume, "cache_gb=0", "workers=1"])

    for name in CHECKPOINTS:
        a = torch.load(uninterrupted / name, map_location="cpu", weights_only=True)
        b = torch.load(out / name, map_location="cpu", weights_only=True)
        assert_same(a, b, name)
    lines = _metrics(out)
    assert len(lines) == len(ref_lines) == 6
    assert lines[-1]["checkpoint_s"] is None  # the line put back from student_last.pt
    for x, y in zip(ref_lines, lines):
        assert_same(x, y, f"metrics {x['stage']} {x['epoch']}")
    ref_eval = json.loads((uninterrupted / "eval.json").read_text())
    got = json.loads((out / "eval.json").read_text())
    assert got.pop("checkpoint") == str(out / "student.pt")
    assert ref_eval.pop("checkpoint") == str(uninterrupted / "student.pt")
    assert got == ref_eval
    cfg_a, cfg_b = (yaml.safe_load((r / "config.yaml").read_text()) for r in (uninterrupted, out))
    for cfg in (cfg_a, cfg_b):  # where each run went, and how it loaded its data
        cfg.pop("out"), cfg["machine"].pop("cache_gb"), cfg["machine"].pop("workers")
    assert cfg_a == cfg_b
    assert not list(out.glob(".*tmp*"))


def test_an_epoch_does_not_depend_on_what_was_drawn_before_it():
    """The random streams of an epoch are seeded from (seed, stage, epoch, stream, rank) alone."""
    from caml_seg.core.seeding import STREAMS, stream_seed

    seeds = {stream_seed(0, st, e, s, r) for st in ("teacher", "student") for e in range(50) for s in STREAMS
             for r in range(4)}
    assert len(seeds) == 2 * 50 * len(STREAMS) * 4  # no two streams share a seed
    assert stream_seed(3, "student", 7, "augment") == stream_seed(3, "student", 7, "augment", rank=0)


def test_sparse_checkpoints_resume_from_the_last_write(uninterrupted, tiny_dataset, tmp_path):
    """With the resumable checkpoint written every 2nd epoch, a kill in epoch 3 loses epoch 3 only:
    the resumed run restarts from epoch 2's checkpoint, drops epoch 3's partial record, and ends
    exactly where the run that wrote it every epoch ends (how often it is saved changes nothing)."""
    out = tmp_path / "sparse"
    args = _args(tiny_dataset, out, "checkpoint_every=2")
    # killed in the middle of teacher epoch 1, before any resumable checkpoint: nothing to resume from
    _run(args, kill="teacher:step:2")
    assert not (out / "teacher_last.pt").exists() and not (out / "teacher.pt").exists()
    # restarted from scratch with --resume, killed in the middle of teacher epoch 3
    _run(["train", "--out", str(out), "--resume"], kill=f"teacher:step:{2 * STEPS_PER_EPOCH + 2}")
    assert _epoch(out / "teacher_last.pt") == 2
    assert _epoch(out / "teacher.pt") <= 2  # the best checkpoint is written at the same moments
    assert [x["epoch"] for x in _metrics(out)] == [1, 2]  # epoch 1's line, written without a checkpoint
    _run(["train", "--out", str(out), "--resume"])
    for name in CHECKPOINTS:
        a = torch.load(uninterrupted / name, map_location="cpu", weights_only=True)
        b = torch.load(out / name, map_location="cpu", weights_only=True)
        assert_same(a, b, name)
    for x, y in zip(_metrics(uninterrupted), _metrics(out), strict=True):
        assert_same(x, y, f"metrics {x['stage']} {x['epoch']}")


def test_checkpoint_cadence():
    """``save_due``: every N epochs, after the minutes have passed, and always after the last epoch."""
    import time as _time

    from caml_seg.training.config import preset_config
    from caml_seg.training.engine import Stage

    st = Stage.__new__(Stage)
    st.epochs = 7
    st.cfg = preset_config("default").copy(checkpoint_every=3, checkpoint_minutes=0.0)
    st.saved_at = _time.monotonic()
    assert [e for e in range(1, 8) if st.save_due(e)] == [3, 6, 7]
    st.cfg = preset_config("default").copy(checkpoint_every=0, checkpoint_minutes=10.0)
    assert [e for e in range(1, 8) if st.save_due(e)] == [7]
    st.saved_at = _time.monotonic() - 601.0
    assert st.save_due(1)

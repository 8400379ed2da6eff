"""``caml-seg experiment --jobs 2`` and ``--cluster ray``: the same results.json figures as the runs
one after another, and a job killed while it trains costs its own unfinished epoch, nothing else.

The experiment: FCN beside CAML, then the two-robot RGB student, which reuses CAML's teacher and so
starts after it. Every run gets one torch thread in every mode (``threads=1``): float sums depend on
the thread count, and training carries a last-bit difference on into other figures.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from caml_seg.cli import main

REPO = Path(__file__).resolve().parent.parent
TINY = ["epochs=2", "size=64", "batch_size=4", "progress=false", "encoder=tiny", "workers=0", "lr=0.01", "threads=1",
        "checkpoint_every=1"]  # a resumable checkpoint after each epoch: a killed run keeps its finished epochs


def args(out: Path, quiet: bool = True) -> list[str]:
    return ["experiment", "--worlds", "indoor", "--seeds", "0", "--frames", "6", "--sequences", "3",
            "--test-sequences", "1", "--gen-size", "64", "--pretrain-sequences", "0", "--extras=", "--only", "fcn,rgb2",
            "--out", str(out), "--results", str(out / "results.md"), *(["--quiet"] if quiet else []), *TINY]


def figures(out: Path) -> dict:
    world = json.loads((out / "results.json").read_text())["worlds"]["indoor"]
    return {"val": world["rows"], "test": world["test"]["rows"], "curves": world["curves"], "gaps": world["gaps"]}


def caml_seg(*argv) -> subprocess.Popen:
    """caml-seg in a process of its own, with the test-only encoder=tiny registered; the processes
    its --jobs spawn import run_caml_seg.py again as their main module, and so register it too."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    return subprocess.Popen([sys.executable, str(REPO / "tests" / "run_caml_seg.py"), *argv], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    """The experiment run one run after another in this process (CAML_SEG_DATA set for the module:
    every mode trains on the same generated datasets)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CAML_SEG_DATA", str(tmp_path_factory.mktemp("data")))
        out = tmp_path_factory.mktemp("sequential")
        threads = torch.get_num_threads()
        try:
            assert main(args(out)) == 0
        finally:
            torch.set_num_threads(threads)  # threads=1 set it for this whole process
        seq = figures(out)
        # the figures to agree with are not trivial: every run learned, differently
        mious = [rows[0]["miou"] for rows in seq["val"].values()]
        assert min(mious) > 0.01 and len({round(m, 9) for m in mious}) >= 6, mious
        yield out


@pytest.mark.slow
def test_jobs_side_by_side_give_the_sequential_figures(sequential, tmp_path):
    out = tmp_path / "jobs"
    p = caml_seg(*args(out, quiet=False), "--jobs", "2")
    said, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert figures(out) == figures(sequential)
    runs = {name: out / "indoor" / "seed0" / name for name in ("fcn", "caml", "rgb2")}
    # FCN and CAML were started together; the RGB student once CAML (whose teacher it reuses) had finished
    events = [ln.split(" (")[0].split(" in ")[0] for ln in said.splitlines() if ln.startswith(("started", "finished"))]
    assert events.index("started  indoor seed 0: caml") < events.index("finished indoor seed 0: fcn")
    assert events.index("started  indoor seed 0: rgb2") > events.index("finished indoor seed 0: caml")
    assert len(events) == 6
    pids = set()
    for name, run in runs.items():
        head = (run / "train.log").read_text().splitlines()[0]  # each job logged to its run folder
        assert f"indoor seed 0: {name}: process " in head and ", 1 torch threads, " in head
        pids.add(re.search(r"process (\d+)", head).group(1))
    assert len(pids) == 3 and str(p.pid) not in pids  # a process of its own for each
    assert (out / "results.md").exists()


@pytest.mark.slow
def test_a_local_ray_cluster_gives_the_sequential_figures(sequential, tmp_path):
    import ray  # in the dev extra, as caml-seg[ray]

    # workers import tests/ for encoder=tiny, as conftest.py does here
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([str(REPO / "tests"), str(REPO)])},
                          "worker_process_setup_hook": "tiny_encoder.register"})
    try:
        out = tmp_path / "ray"
        assert main([*args(out), "--cluster", "ray"]) == 0
    finally:
        ray.shutdown()
    assert figures(out) == figures(sequential)
    for name in ("fcn", "caml", "rgb2"):
        head = (out / "indoor" / "seed0" / name / "train.log").read_text().splitlines()[0]
        assert int(re.search(r"process (\d+)", head).group(1)) != os.getpid()  # trained in a Ray worker


@pytest.mark.slow
def test_a_job_killed_while_it_trains_is_redone_alone_and_loses_nothing_else(sequential, tmp_path):
    out = tmp_path / "killed"
    runs = {name: out / "indoor" / "seed0" / name for name in ("fcn", "caml", "rgb2")}
    caml = runs["caml"]
    p = caml_seg(*args(out), "--jobs", "2")
    deadline, pid = time.time() + 300, None
    while pid is None:  # CAML's teacher has finished an epoch: kill its process mid-run
        assert p.poll() is None and time.time() < deadline, "the experiment ended before CAML trained an epoch"
        metrics = caml / "metrics.jsonl"
        if metrics.exists() and metrics.read_text().strip():
            pid = int(re.search(r"process (\d+)", (caml / "train.log").read_text()).group(1))
        else:
            time.sleep(0.02)
    os.kill(pid, signal.SIGKILL)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 1, err
    assert (f"failed: indoor seed 0: caml: its process ended abruptly (killed, or out of memory); "
            f"run folder {caml}, log {caml / 'train.log'}") in err
    assert "2 of 3 runs did not finish" in err and "indoor seed 0: rgb2: not started" in err, err
    assert (runs["fcn"] / "eval.json").exists() and not (caml / "eval.json").exists()  # FCN finished all the same
    assert not runs["rgb2"].exists() and not (out / "results.md").exists()  # no report of a part
    fcn = {f: f.stat().st_mtime_ns for f in runs["fcn"].iterdir() if f.name != "train.log"}
    epoch = (caml / "metrics.jsonl").read_text().splitlines()[0]

    threads = torch.get_num_threads()
    try:  # rerun, here one run after another in this process (jobs and runs in turn share run folders)
        assert main(args(out)) == 0
    finally:
        torch.set_num_threads(threads)
    assert {f: f.stat().st_mtime_ns for f in fcn} == fcn  # FCN was not trained again
    # CAML resumed: its finished epoch was kept, not redone (a redone one would have other timings)
    assert (caml / "metrics.jsonl").read_text().splitlines()[0] == epoch
    assert (caml / "train.log").read_text().count("=== caml-seg experiment, indoor seed 0: caml") == 1
    assert figures(out) == figures(sequential)  # nothing lost: the numbers of an uninterrupted experiment


def test_the_cluster_option_without_ray_or_a_cluster_is_a_usage_error(monkeypatch, tmp_path, capsys):
    from caml_seg.experiment.cluster import parse_cluster

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert parse_cluster("ray") == "auto" and parse_cluster("ray:10.0.0.1:6379") == "10.0.0.1:6379"
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")
    assert parse_cluster("ray") == "head:6379" and parse_cluster("ray:other:1") == "other:1"
    monkeypatch.setitem(sys.modules, "ray", None)  # as where it is not installed: import ray fails
    base = ["experiment", "--worlds", "indoor", "--seeds", "0", "--out", str(tmp_path / "runs"), "--quiet"]
    for extra, message in ((["--cluster", "ray"], "pip install 'caml-seg[ray]'"),
                           (["--cluster", "slurm"], "--cluster takes ray or ray:ADDRESS"),
                           (["--jobs", "2", "--cluster", "ray"], "--jobs runs on this machine"),
                           (["--jobs", "0"], "--jobs must be at least 1"),
                           (["--jobs", "2", "--gpus-per-run", "1"], "what each run asks of a --cluster")):
        assert main(base + extra) == 2, extra
        assert message in capsys.readouterr().err, extra
    assert not (tmp_path / "runs").exists()  # refused before any work

"""The experiment's task graph, run: one :class:`~caml_seg.experiment.protocol.RunTask` per training
run, each started once the tasks it needs have finished (a student after the run whose teacher it
reuses). The datasets and the ImageNet stand-in are made before, once, by the planner
(:mod:`~caml_seg.experiment.runner`).

One scheduler (:func:`execute`), three ways to run a task:

* :class:`InProcess` (``--jobs 1``, the default): one task after another in this process, as the
  experiment always ran; the first failure stops it.
* :class:`LocalJobs` (``--jobs N``): up to N tasks side by side, each in a fresh process (forked
  from a clean fork server, or spawned) with its share of the torch threads, logging to
  ``train.log`` in its run folder.
* :class:`~caml_seg.experiment.cluster.RayRuns` (``--cluster ray``): every task whose needs are met,
  as a Ray task with its declared CPUs and GPUs, on a run folder every node shares.

With jobs or Ray a failed task is reported with its run folder and log as it fails, the tasks that
need it are not started, every other task still runs, and then :class:`RunsFailed` lists them all.
Rerunning the command redoes only the unfinished runs (:func:`~caml_seg.experiment.protocol.train_run`).
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from contextlib import contextmanager
from pathlib import Path

from caml_seg.core.errors import CamlSegError
from caml_seg.experiment.protocol import LOG, RunTask, run_task


class RunsFailed(CamlSegError):
    """Some runs did not finish (every other one did): one line each, with its run folder and log."""


class InProcess:
    """Each task at once, in this process; an exception stops the experiment there."""

    limit = 1

    def __init__(self, progress: bool = True):
        self.progress = progress

    def submit(self, task: RunTask) -> Future:
        if self.progress:
            print(f"\n=== {task.label} ===", flush=True)
        fut: Future = Future()
        fut.set_result(run_task(task))
        return fut

    def finished(self, fut: Future) -> None:
        pass

    def close(self) -> None:
        pass


#: what the fork server imports once, so that each job's process starts with them loaded (smp's
#: encoders bring timm, torchvision and torch._dynamo: about 3 s a job when each imported them)
PRELOAD = ["__main__", "torch", "segmentation_models_pytorch.encoders", "caml_seg.experiment.graph",
           "caml_seg.training.train", "caml_seg.training.evaluate"]


def _start_method():
    """A fork server where there is one (a clean process that has imported :data:`PRELOAD` and
    forks each job from there: no threads of this process are forked, and torch is not imported
    again by each job), else spawn."""
    import multiprocessing

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


class LocalJobs:
    """Up to ``jobs`` tasks at once, each in a process of its own (:func:`_start_method`) with
    ``threads`` torch threads. Each process is a pool of one, so that a process that dies (killed,
    out of memory) fails its own task only: a shared pool would break every task it holds."""

    def __init__(self, jobs: int, threads: int):
        self.limit, self.threads, self.pools = jobs, threads, {}

    def submit(self, task: RunTask) -> Future:
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(1, mp_context=_start_method())
        fut = pool.submit(job, task, self.threads)
        self.pools[fut] = pool
        return fut

    def finished(self, fut: Future) -> None:
        self.pools.pop(fut).shutdown()

    def close(self) -> None:
        for pool in self.pools.values():
            pool.shutdown(wait=False, cancel_futures=True)


def job(task: RunTask, threads: int | None = None) -> dict:
    """One task in a worker process (of ``--jobs`` or Ray): ``threads`` torch threads, its output
    appended to ``train.log`` in its run folder (the traceback too, when it fails)."""
    import socket
    import traceback

    import torch

    from caml_seg.core.errors import DataError

    host = socket.gethostname()
    for path in (task.run_dir.parent, task.data, task.teacher):  # the planner made the first
        if path is not None and not path.exists():
            raise DataError(path, f"not found on {host}: every process of an experiment needs its --out and its "
                                  "datasets (CAML_SEG_DATA) at the same path, on a filesystem every node shares")
    if threads:
        torch.set_num_threads(int(threads))
    task.run_dir.mkdir(exist_ok=True)
    log = task.run_dir / LOG
    gap = "\n" if log.exists() and log.stat().st_size > 0 else ""  # (after a killed try's unfinished line)
    with _logged_to(log):
        print(f"{gap}=== caml-seg experiment, {task.label}: process {os.getpid()} on {host}, "
              f"{torch.get_num_threads()} torch threads, {time.strftime('%Y-%m-%d %H:%M:%S')} ===", flush=True)
        try:
            return run_task(task)
        except BaseException:
            traceback.print_exc()
            raise


@contextmanager
def _logged_to(path: Path):
    """File descriptors 1 and 2 (print, warnings, C libraries alike) appended to ``path``, then back."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    try:
        with open(path, "a") as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                yield
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
    finally:
        for fd in saved:
            os.close(fd)


def _reason(exc: BaseException) -> str:
    from concurrent.futures.process import BrokenProcessPool

    if isinstance(exc, BrokenProcessPool):
        return "its process ended abruptly (killed, or out of memory)"
    lines = [ln for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[-1].strip() if lines else '(no message)'}"


def execute(tasks: list[RunTask], backend, on_done=None, progress: bool = True) -> dict:
    """Run ``tasks`` through ``backend`` (:class:`InProcess`, :class:`LocalJobs`, ``RayRuns``), each
    once the tasks it ``needs`` have finished and at most ``backend.limit`` at once (None: no limit);
    ``on_done(task, outputs)`` after each. Returns task key → :func:`~caml_seg.experiment.protocol.run_task`'s
    output; raises :class:`RunsFailed` after the rest has finished when any failed."""
    outputs: dict = {}
    failed: dict[str, str] = {}
    pending, running = list(tasks), {}
    say = progress and not isinstance(backend, InProcess)
    for task in tasks:  # a worker that does not see this folder is on a filesystem the others do not share
        task.run_dir.parent.mkdir(parents=True, exist_ok=True)
    try:
        while pending or running:
            for task in list(pending):
                lost = next((n for n in task.needs if n in failed), None)
                if lost is not None:
                    pending.remove(task)
                    failed[task.key] = f"{task.label}: not started, as the run whose teacher it reuses did not finish"
                elif all(n in outputs for n in task.needs) and (backend.limit is None or len(running) < backend.limit):
                    pending.remove(task)
                    running[backend.submit(task)] = task, time.time()
                    if say:
                        print(f"started  {task.label} (log: {task.run_dir / LOG})", flush=True)
            if not running:
                if pending:
                    raise RuntimeError(f"tasks need tasks outside the graph: {[t.key for t in pending]}")
                break  # the last tasks were not started: they needed one that failed
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in [f for f in running if f in done]:  # in the order they started
                task, started = running.pop(fut)
                backend.finished(fut)
                try:
                    outputs[task.key] = fut.result()
                except Exception as exc:  # noqa: BLE001 - reported with its folder and log; the rest goes on
                    failed[task.key] = (f"{task.label}: {_reason(exc)}; run folder {task.run_dir}, "
                                        f"log {task.run_dir / LOG}")
                    print(f"caml-seg experiment: failed: {failed[task.key]}", file=sys.stderr, flush=True)
                    continue
                if say:
                    print(f"finished {task.label} in {time.time() - started:.0f} s", flush=True)
                if on_done is not None:
                    on_done(task, outputs)
    finally:
        backend.close()
    if failed:
        raise RunsFailed(f"{len(failed)} of {len(tasks)} runs did not finish (the other runs did; rerun the same "
                         "command to redo only these):\n  " + "\n  ".join(failed.values()))
    return outputs

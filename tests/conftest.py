"""Shared fixtures: a tiny two-robot dataset, generated once per test session.

``toy_world`` writes a procedural two-robot world in the caml-seg format: the ground robot sees
a wall above a floor with boxes and a person in front, the drone sees the same layout from above.
Classes differ in colour (with per-frame lighting and pixel noise) and in depth (with invalid
holes), and the top two rows of every label are 255 (ignore), so every part of the pipeline —
both robots, both modalities, ignored pixels — is exercised in a few seconds.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from caml_seg.data import DatasetWriter, depth_to_mm

CLASSES = [
    {"id": 0, "name": "floor", "color": [128, 64, 128]},
    {"id": 1, "name": "wall", "color": [102, 102, 156]},
    {"id": 2, "name": "box", "color": [250, 170, 30]},
    {"id": 3, "name": "person", "color": [220, 20, 60]},
]
AGENTS = [
    {"name": "ground", "role": "ground", "modalities": ["rgb", "depth"]},
    {"name": "drone", "role": "aerial", "modalities": ["rgb", "depth"]},
]
GROUND_RGB = np.array([[110, 85, 60], [200, 200, 185], [190, 120, 40], [200, 40, 70]], np.float32)
AERIAL_RGB = np.array([[90, 90, 90], [30, 30, 30], [220, 150, 60], [230, 60, 90]], np.float32)


def _layout(rng, size):
    label = np.zeros((size, size), np.uint8)
    horizon = int(rng.integers(size // 3, size // 2))
    label[:horizon] = 1
    depth = np.empty((size, size), np.float32)
    rows = np.arange(size, dtype=np.float32)[:, None]
    depth[:] = 1.0 + 4.0 * np.clip((size - rows) / (size - horizon), 0, 1)
    depth[:horizon] = 5.0
    for _ in range(int(rng.integers(1, 3))):
        w, h = int(rng.integers(size // 6, size // 3)), int(rng.integers(size // 6, size // 3))
        x0, y1 = int(rng.integers(0, size - w)), int(rng.integers(horizon + h // 2, size))
        label[max(0, y1 - h):y1, x0:x0 + w] = 2
        depth[max(0, y1 - h):y1, x0:x0 + w] = 2.5
    if rng.random() < 0.8:
        w, h = size // 10, int(size * 0.45)
        x0, y1 = int(rng.integers(0, size - w)), int(rng.integers(horizon + 4, size))
        label[max(0, y1 - h):y1, x0:x0 + w] = 3
        depth[max(0, y1 - h):y1, x0:x0 + w] = 3.0
    return label, depth


def _render(label, palette, rng):
    light = rng.uniform(0.8, 1.2)
    rgb = palette[label] * light + rng.normal(0, 10, (*label.shape, 3))
    return np.clip(rgb, 0, 255).astype(np.uint8)


def toy_world(root, frames: int = 8, sequences: int = 3, size: int = 64, seed: int = 0, drone_labels: bool = False):
    """Write the procedural world to ``root`` and return it (see the module docstring);
    ``drone_labels`` also writes the drone's labels (its layout, seen rotated)."""
    rng = np.random.default_rng(seed)
    names = [f"seq_{i:03d}" for i in range(sequences)]
    writer = DatasetWriter(root, name="toy", source="synthetic", classes=CLASSES, agents=AGENTS, ego="ground",
                           sequences=names, meta={"seed": seed})
    k = [[size, 0, (size - 1) / 2], [0, size, (size - 1) / 2], [0, 0, 1]]
    for seq in names:
        for i in range(frames):
            label, depth = _layout(rng, size)
            holes = rng.random(depth.shape) < 0.05
            g_depth = np.where(holes, 0.0, depth + rng.normal(0, 0.02, depth.shape))
            g_label = label.copy()
            g_label[:2] = 255
            a_label = np.ascontiguousarray(np.rot90(label))
            agents = {
                "ground": {"stamp": i / 10, "K": k, "T_world_cam": np.eye(4), "rgb": _render(label, GROUND_RGB, rng),
                           "depth": depth_to_mm(g_depth), "label": g_label},
                "drone": {"stamp": i / 10 + 0.01, "K": k, "T_world_cam": np.eye(4),
                          "rgb": _render(a_label, AERIAL_RGB, rng), "depth": depth_to_mm(8.0 - np.rot90(depth))},
            }
            if drone_labels:
                agents["drone"]["label"] = a_label
            writer.write_frame(seq, i, i / 10, agents)
    return root


#: under pytest-xdist (``-n 2``, pyproject.toml): this process's worker name ("gw0", ...), else None
WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if WORKER:  # and one thread for the commands the tests start, so that two workers do not oversubscribe two cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config):
    """In every process that runs tests, before any test module: encoder=tiny registered, and
    torchvision imported. torchvision pulls in triton, which links its own LLVM: if MuJoCo's Mesa
    renderer (llvmpipe, also LLVM) is loaded first in a process, importing triton afterwards
    segfaults; loaded in this order both work (test_sim_worlds renders in the pytest process).
    pytest-xdist's controller runs no test: it skips them (smp, timm, torchvision and torch were
    5–7 s of CPU there, before it started the workers)."""
    controller = not hasattr(config, "workerinput") and config.getoption("numprocesses", None) not in (None, 0)
    if not controller:
        import tiny_encoder  # noqa: F401 - registers encoder=tiny (tests only) in smp's encoder registry
        import torchvision  # noqa: F401


def built_once(tmp_path_factory, name: str, build) -> Path:
    """The folder ``name``, written by ``build(folder)`` once per test session. Under pytest-xdist
    every worker is a session of its own: the workers share one folder beside their own temporary
    folders (pytest-xdist's documented pattern), the first to ask builds it while the others wait
    on its file lock, and a build that failed is done again rather than used."""
    if WORKER is None:
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    from filelock import FileLock

    shared = tmp_path_factory.getbasetemp().parent  # the controller's base folder, above every worker's
    folder, done = shared / name, shared / f"{name}.built"
    with FileLock(str(shared / f"{name}.lock")):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Three sequences of eight 64² frames of the procedural two-robot world."""
    return built_once(tmp_path_factory, "toy", lambda d: toy_world(d, frames=8, sequences=3, size=64, seed=0))


@pytest.fixture(scope="session")
def drone_labelled_dataset(tmp_path_factory):
    """The tiny world with the drone's labels too (three sequences of eight 64² frames)."""
    return built_once(tmp_path_factory, "toy-drone",
                      lambda d: toy_world(d, frames=8, sequences=3, size=64, seed=1, drone_labels=True))


class _Runs:
    """``runs(variant)``: the run folder of ``variant`` trained on ``tiny_dataset``, ``epochs``
    epochs per stage at 64², trained on first use and shared by every test of the session that
    needs a real run. On the tiny encoder (tiny_encoder.py), so only processes that register it
    can load them: what these runs show (every variant learns, a complete run folder, evaluation
    with robots left out) is not about ResNet-18, and a ResNet-18 CAML run writes 1.2 GB of
    checkpoints. The tiny encoder needs more steps and a larger rate than ResNet-18 to learn the
    world: at 8 epochs and lr 0.01 every variant's best validation mIoU is 0.1 or more above the
    bar test_train sets; at ResNet-18's 3 epochs and lr 0.001 the tiny students stay at the
    majority baseline."""

    epochs = 8
    settings = ["size=64", "batch_size=4", "workers=0", "progress=false", "encoder=tiny", "lr=0.01"]

    def __init__(self, data, tmp_path_factory):
        self.data, self.tmp_path_factory, self.done = data, tmp_path_factory, {}

    def __call__(self, variant: str):
        from caml_seg.cli import main

        def train(out):
            assert main(["train", "--variant", variant, "--data", str(self.data), "--out", str(out),
                         f"epochs={self.epochs}", *self.settings]) == 0

        if variant not in self.done:  # under pytest-xdist, trained by one worker for all
            self.done[variant] = built_once(self.tmp_path_factory, f"runs-{variant}", lambda d: train(d / variant)) / variant
        return self.done[variant]


@pytest.fixture(scope="session")
def runs(tiny_dataset, tmp_path_factory):
    return _Runs(tiny_dataset, tmp_path_factory)


def pytest_collection_modifyitems(items):
    """The test files with a test marked ``slow`` first, each file's tests kept together and in
    order: pyproject's ``--dist loadscope --no-loadscope-reorder`` hands the files to the two
    workers in this order, so the long files start at once, side by side, and the short ones fill
    in after them (by default pytest-xdist hands out the files with the most tests first, and a file
    of four long tests came last, one worker running it alone while the other had finished)."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)  # a stable sort: otherwise collection order


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    import torch

    # one thread a worker under pytest-xdist (one worker a core), else both cores
    torch.set_num_threads(1 if WORKER else 2)


@pytest.fixture(scope="session")
def coped_release_import(tmp_path_factory):
    """A one-sequence synthetic recording (40 frames, 0.5 s apart) as a CoPeD release, imported."""
    from caml_seg.cli import main

    def build(root):
        rel = root / "CoPeD"
        assert main(["generate", "--format", "coped-release", "--out", str(rel), "--sequences", "1", "--frames",
                     "40", "--fps", "2", "--size", "64", "--no-progress"]) == 0
        calib = rel / "sequence" / "indoor" / "seq_000" / "calib" / "race1_cam1_color.yaml"
        assert main(["import-coped", "--release", str(rel), "--sequence", "seq_000", "--ground", "ptah", "--aerial",
                     "race1", "--out", str(root / "imported"), "--classes", str(rel / "classes.json"),
                     "--aerial-intrinsics", str(calib), "--workers", "0", "--quiet"]) == 0

    return built_once(tmp_path_factory, "coped-release", build) / "imported"

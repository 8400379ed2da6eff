"""Frames of a dataset, one at a time, as the arrays the viewer and the PNG strips show.

Keyed by role (``ground``, ``aerial``) like :mod:`caml_seg.data.torch_dataset`, so entity paths
are the same for synthetic data (``ground``/``drone``) and CoPeD (``wanda``/``race1``). Frames
are read lazily: a long sequence never sits in memory, only its ``frames.jsonl`` lines (poses).

When ``size`` is given every image is resized to ``size``×``size`` with the same interpolation
the torch Dataset uses, and the intrinsics are scaled with it, so what is logged is exactly what
a model sees and the point clouds still line up.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from caml_seg.core.errors import DataError, UsageError
from caml_seg.data.check import read_agent
from caml_seg.data.format import MODALITIES, ROLES, DatasetReader, depth_to_metres
from caml_seg.data.register import plane_warp, scale_intrinsics
from caml_seg.data.samples import normalize_rgb, resize


@dataclass
class AgentFrame:
    """One robot at one frame: its images (None where absent), intrinsics and pose."""

    name: str
    role: str
    stamp: float
    K: np.ndarray  # (3, 3) pixels, for the images below
    T_world_cam: np.ndarray  # (4, 4) camera → world, OpenCV camera axes
    rgb: np.ndarray | None = None  # (H, W, 3) uint8
    depth_mm: np.ndarray | None = None  # (H, W) uint16 millimetres, 0 = invalid
    label: np.ndarray | None = None  # (H, W) uint8 class ids, 255 = ignore
    #: what ``depth_mm`` holds: ``mm``, or ``relative`` (an estimate, no unit; datasets/README.md)
    depth_kind: str = "mm"

    @property
    def depth(self) -> np.ndarray | None:
        """Depth in metres (float32, 0 = invalid); nominal metres for a relative estimate."""
        return None if self.depth_mm is None else depth_to_metres(self.depth_mm, self.depth_kind)

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) of this robot's images; from the principal point when it has none."""
        for img in (self.rgb, self.depth_mm, self.label):
            if img is not None:
                return int(img.shape[1]), int(img.shape[0])
        return int(round(2 * self.K[0, 2] + 1)), int(round(2 * self.K[1, 2] + 1))


@dataclass
class Frame:
    sequence: str
    index: int
    time: float
    agents: dict[str, AgentFrame] = field(default_factory=dict)  # role → AgentFrame


def load_agent(reader: DatasetReader, sequence: str, frame: dict, name: str, role: str,
               size: int | None) -> AgentFrame:
    entry = frame["agents"][name]
    images = read_agent(reader, sequence, frame, name, ("rgb", "depth", "label"))
    K = np.asarray(entry["K"], dtype=np.float64)
    if size is not None:
        native = next((img for img in images.values() if img is not None), None)
        if native is not None:
            K = scale_intrinsics(K, (native.shape[1], native.shape[0]), (size, size))
        images = {k: None if v is None else resize(v, size, k) for k, v in images.items()}
    return AgentFrame(name=name, role=role, stamp=float(entry["stamp"]), K=K,
                      T_world_cam=np.asarray(entry["T_world_cam"], dtype=np.float64),
                      rgb=images["rgb"], depth_mm=images["depth"], label=images["label"],
                      depth_kind=reader.info.agent(name).depth)


def select_sequences(reader: DatasetReader, sequences: Sequence[str] | None) -> list[str]:
    if not sequences:
        return list(reader.sequences)
    unknown = [s for s in sequences if s not in reader.sequences]
    if unknown:
        raise UsageError(f"sequences {unknown} are not in {reader.root} (it has {reader.sequences})")
    return list(sequences)


def count_frames(reader: DatasetReader, sequences: Sequence[str], every: int = 1,
                 max_frames: int | None = None) -> int:
    n = sum(len(reader.frames(s)[::every]) for s in sequences)
    return n if max_frames is None else min(n, max_frames)


def iter_frames(reader: DatasetReader, sequences: Sequence[str], size: int | None = None, every: int = 1,
                max_frames: int | None = None, skips=None) -> Iterator[Frame]:
    """Frames of ``sequences`` in order, every ``every``-th, at most ``max_frames`` in all.

    A frame with bad files raises its DataError, or with ``skips`` (a
    :class:`~caml_seg.data.samples.SkipLog`) is counted there and left out."""
    if every < 1:
        raise UsageError(f"--every must be at least 1, got {every}")
    if size is not None and size < 8:
        raise UsageError(f"--size must be at least 8 pixels, got {size}")
    role_of = {a.name: a.role for a in reader.info.agents}
    n = 0
    for seq in sequences:
        for frame in reader.frames(seq)[::every]:
            if max_frames is not None and n >= max_frames:
                return
            try:
                agents = {role_of[name]: load_agent(reader, seq, frame, name, role_of[name], size)
                          for name in frame["agents"]}
            except DataError as exc:
                if skips is None:
                    raise
                skips.add((str(reader.root), seq, int(frame["index"])), exc.path, exc.message)
                continue
            yield Frame(sequence=seq, index=int(frame["index"]), time=float(frame["time"]), agents=agents)
            n += 1


def camera_centers(reader: DatasetReader, sequence: str) -> dict[str, np.ndarray]:
    """role → (N, 3) camera positions over ``sequence`` (from frames.jsonl only, no images)."""
    role_of = {a.name: a.role for a in reader.info.agents}
    centers: dict[str, list] = {}
    for frame in reader.frames(sequence):
        for name, entry in frame["agents"].items():
            centers.setdefault(role_of[name], []).append([row[3] for row in entry["T_world_cam"][:3]])
    return {role: np.asarray(c, dtype=np.float64) for role, c in centers.items()}


def registered(frame: Frame, plane_z: float, ego: str = "ground") -> Frame:
    """``frame`` with every other robot's images warped into the ``ego`` robot's camera through
    the plane ``z = plane_z`` (``register_aerial=ground_plane``, :mod:`caml_seg.data.register`);
    without the ego robot at the frame the others are left out (they cannot be registered). Only
    the images change (K and pose stay the robot's own): a model's input, not a point cloud."""
    me = frame.agents.get(ego)
    agents = {}
    for role, a in frame.agents.items():
        if role == ego:
            agents[role] = a
        elif me is not None:
            warp = plane_warp(me.K, me.T_world_cam, a.K, a.T_world_cam, plane_z, me.resolution, a.resolution)
            agents[role] = replace(a, rgb=None if a.rgb is None else warp.apply(a.rgb, "rgb"),
                                   depth_mm=None if a.depth_mm is None else warp.apply(a.depth_mm, "depth"),
                                   label=None if a.label is None else warp.apply(a.label, "label"))
    return replace(frame, agents=agents)


def model_batch(frame: Frame, size: int) -> dict:
    """The frame as a batch of one in :func:`caml_seg.data.torch_dataset.collate`'s structure
    (``inputs``/``present`` by role and modality), preprocessed like ``SegmentationDataset``."""
    import torch

    inputs: dict = {}
    present: dict = {}
    for role in ROLES:
        agent = frame.agents.get(role)
        inputs[role], present[role] = {}, {}
        for m in MODALITIES:
            img = None if agent is None else (agent.rgb if m == "rgb" else agent.depth_mm)
            if img is not None and img.shape[:2] != (size, size):
                raise ValueError(f"{role} {m} is {img.shape[:2]}, expected {size}x{size}: load frames with size={size}")
            if m == "rgb":
                x = np.zeros((3, size, size), np.float32) if img is None else normalize_rgb(img)
            else:
                x = (np.zeros((1, size, size), np.float32) if img is None
                     else depth_to_metres(img, agent.depth_kind)[None])
            inputs[role][m] = torch.from_numpy(x)[None]
            present[role][m] = torch.tensor([img is not None])
    return {"inputs": inputs, "present": present}

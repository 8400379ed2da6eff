"""PyTorch view of a caml-seg dataset: per-role, per-modality tensors with presence masks.

A sample is::

    {"inputs":  {"ground": {"rgb": (3,S,S) float32, "depth": (1,S,S) float32}, "aerial": {...}},
     "present": {"ground": {"rgb": bool (), "depth": bool ()}, "aerial": {...}},
     "label":   (S,S) int64, 255 = ignore  (the ego robot's label),
     "meta":    {"sequence": str, "index": int}}

and with ``aux_labels`` also ``"aux_label": {"aerial": (S,S) int64}``, each non-ego robot's
label of its own view (255 where it has none), for the auxiliary heads.

With ``register_aerial="ground_plane"`` every non-ego robot's images (and its aux label) are
warped into the ego camera's pixel grid through the world's ground plane from the frame's poses
(:mod:`caml_seg.data.register`), after the cache: pixels that cannot be registered are 0 in RGB
and depth, 255 in the label; at a frame without the ego robot the other robots are absent.

Keys are roles (``ground``, ``aerial``), never the dataset's own agent names, so one model serves
synthetic data (``ground``/``drone``) and CoPeD (``wanda``/``race1``) alike. Inputs that are
absent at a frame (a robot dropped a frame, a sensor is missing) are zeros with ``present`` False,
so batches always have the same structure and models read the masks.

Normalisation: RGB is scaled to [0, 1] and standardised with the ImageNet mean and std (what a
torchvision ResNet-18 expects). Depth stays in metres with 0 meaning invalid; models normalise it.
A robot whose depth is a relative estimate (``agents[].depth: relative``, CoPeD's depth videos)
arrives as nominal metres, linear in the estimate (:func:`~caml_seg.data.io.depth_to_metres`).
Resizing to the square side ``size``: RGB with area (down) or bilinear (up) interpolation, depth
and labels with centre-aligned nearest neighbour (``INTER_NEAREST_EXACT``: output pixel i takes
the input pixel under its centre, (i + ½)·scale) so that no depth or class is invented at edges
and both stay registered with the RGB (plain ``INTER_NEAREST`` samples floor(i·scale), up to
(scale − 1)/2 px off: 0.67 px of the input at 224 → 96).

With a :class:`FrameCache` attached, decoded and resized images are kept in memory (uint8 RGB,
uint16 depth, uint8 labels at the training size) and later epochs only normalise and collate.

Bad data (a corrupt PNG, images that do not fit each other or K, labels outside the class
table, a robot listed at a frame with its files gone; see :func:`caml_seg.data.check.read_agent`)
raises a :class:`DataError` naming the file. With a :class:`SkipLog` (``--skip-bad``) the frame is
skipped instead and counted: a frames.jsonl line that is not valid is left out when the dataset
is built, a frame that fails while :meth:`SegmentationDataset.fill_cache` decodes is dropped from
the dataset, and one that fails later becomes a :class:`BadFrame` that :func:`collate` leaves out
of its batch and carries in ``batch["skipped"]``, so that the process consuming the loader counts
it (:func:`take_skips`) whichever DataLoader worker read it. In a worker a bad frame always
travels that way, so that the consumer raises it as the DataError it is (a worker's exception
would reach the main process as a RuntimeError holding a traceback).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, get_worker_info

from caml_seg.core.errors import DataError, UsageError
from caml_seg.data.check import read_agent
from caml_seg.data.format import IGNORE_INDEX, MODALITIES, ROLES, DatasetReader, depth_to_metres
from caml_seg.data.register import check_mode, ground_plane_z, register_views
from caml_seg.data.samples import (  # noqa: F401 (re-exported: the sample's torch-free parts)
    RGB_MEAN,
    RGB_STD,
    BadFrame,
    SkipLog,
    normalize_rgb,
    resize,
    resolve_roles,
)
from caml_seg.data.splits import _SLICE, FrameRange, parse_selection  # noqa: F401 (parse_selection re-exported)


def raw_or_bad(ds, i: int):
    """``ds.raw(i)``, or the :class:`BadFrame` that stands for it when a file of the frame fails to
    read and the dataset skips bad frames (``ds.skips``) or runs in a loader worker, where the
    error would otherwise end the whole run; in the main process without skipping it is raised."""
    try:
        return ds.raw(i)
    except DataError as exc:
        if ds.skips is None and get_worker_info() is None:
            raise
        return BadFrame(ds.frame_key(i), str(exc.path), exc.message)


def take_skips(batch: dict, skips: SkipLog | None) -> bool:
    """Count the frames :func:`collate` left out of ``batch`` into ``skips`` (without a SkipLog,
    raise the first as its DataError); True when the batch still holds frames."""
    for bad in batch.get("skipped", ()):
        if skips is None:
            raise DataError(bad.path, bad.message)
        skips.add(bad.key, bad.path, bad.message)
    return batch["label"] is not None


class SegmentationDataset(Dataset):
    """Frames of one or more sequences as model-ready samples (see module docstring).

    ``root``: the dataset folder, or its open :class:`DatasetReader` (several datasets of one
    dataset then share one parse of its dataset.json; a reader opened with ``skip_bad`` when
    ``skips`` is given). ``skips``: a :class:`SkipLog` turns bad frames into counted skips; None
    (default) raises. ``register_aerial``: ``"none"`` (default) or ``"ground_plane"`` (see the
    module docstring). ``size``: the square side samples are resized to (None: the training
    config's default, 96).
    """

    def __init__(
        self,
        root: str | Path | DatasetReader,
        sequences: Sequence[str | FrameRange] | None = None,
        size: int | None = None,
        roles: Sequence[str] = ROLES,
        modalities: Sequence[str] = MODALITIES,
        labeled_only: bool = True,
        clean: bool = False,
        cache: FrameCache | None = None,
        skips: SkipLog | None = None,
        aux_labels: bool = False,
        register_aerial: str = "none",
    ):
        self.cache = cache
        #: also load every non-ego robot's own label (sample["aux_label"][role]; auxiliary heads)
        self.aux_labels = bool(aux_labels)
        self.cached = False  # True once fill_cache() has decoded every frame (loaders then need no workers)
        self.skips = skips
        if isinstance(root, DatasetReader) and root.skip_bad != (skips is not None):
            raise ValueError(f"the reader of {root.root} skips bad frames only when a SkipLog is given")
        self.reader = root if isinstance(root, DatasetReader) else DatasetReader(root, skip_bad=skips is not None)
        self.root = self.reader.root
        info = self.reader.info
        if size is None:  # the training config's default side
            from caml_seg.data.presets import preset_setting

            size = preset_setting("default", "size")
        self.size = int(size)
        self.roles = tuple(roles)
        self.modalities = tuple(modalities)
        self.clean = clean
        for m in self.modalities:
            if m not in MODALITIES:
                raise UsageError(f"unknown modality {m!r}; known: {', '.join(MODALITIES)}")
        self.agent_of_role = {}
        #: how each robot's depth PNGs read as metres (datasets/README.md, "Depth")
        self.depth_kind = {}
        for role in self.roles:
            try:
                self.agent_of_role[role] = info.agent(role).name
                self.depth_kind[role] = info.agent(role).depth
            except KeyError:
                self.agent_of_role[role] = None  # the dataset has no such robot: always absent
                self.depth_kind[role] = "mm"
        self.ego = info.ego
        self.register_aerial = check_mode(register_aerial)
        #: world z of the plane the non-ego views are registered through (None: not registered)
        self.plane_z = ground_plane_z(info, self.root) if register_aerial == "ground_plane" else None
        seqs = list(sequences) if sequences is not None else info.sequences
        unknown = [s for s in seqs if isinstance(s, str) and s not in info.sequences and not _SLICE.match(s)]
        if unknown:
            raise UsageError(f"sequences {unknown} are not in {self.root} (it has {info.sequences})")
        ranges = [FrameRange.of(s, info.sequences) for s in seqs]
        self.sequences = [str(r) for r in ranges]  # names, or seq[lo:hi] for a range of frames
        self.items: list[tuple[str, dict]] = []
        for r in ranges:
            seq = r.sequence
            for frame in self.reader.frames(seq):
                if frame["index"] not in r:
                    continue
                ego = frame["agents"].get(self.ego)
                if labeled_only and (
                    ego is None or not self.reader.path(seq, self.ego, "label", ego["file"]).exists()
                ):
                    continue
                self.items.append((seq, frame))
        for exc in self.reader.skipped:  # frames.jsonl lines that are not valid (skip_bad only)
            skips.add((str(exc.path), exc.message), exc.path, exc.message)
        cv2.setNumThreads(1)  # DataLoader workers parallelise; cv2's own threads would oversubscribe

    @property
    def classes(self) -> list[dict]:
        return self.reader.info.classes

    @property
    def num_classes(self) -> int:
        return self.reader.info.num_classes

    def __len__(self) -> int:
        return len(self.items)

    def frame_key(self, i: int) -> tuple:
        """What identifies frame ``i`` in a :class:`SkipLog`."""
        seq, frame = self.items[i]
        return str(self.root), seq, int(frame["index"])

    def raw(self, i: int) -> dict:
        """Frame ``i`` decoded, checked and resized, before normalisation: ``{(role, modality):
        uint8 RGB (S,S,3) | uint16 depth in mm (S,S) | None, "label": uint8 (S,S) | None}``.
        Served from the :class:`FrameCache` when one is attached; bad files raise DataError. With
        ``register_aerial``, the non-ego robots' images are registered (warped after the cache)."""
        seq, frame = self.items[i]
        out = {}
        label = None
        for role in self.roles:
            agent = self.agent_of_role[role]
            own = agent == self.ego
            kinds = (*self.modalities, "label") if own or self.aux_labels else self.modalities
            images = {} if agent is None else self._images(seq, frame, agent, kinds)
            if self.plane_z is not None and not own and agent in frame["agents"]:
                images = register_views(images, frame["agents"].get(self.ego), frame["agents"][agent],
                                        self.plane_z, self.size, self.reader.info.meta)
            for m in self.modalities:
                out[role, m] = images.get(m)
            if own:
                label = images.get("label", label)
            elif self.aux_labels:
                out[role, "label"] = images.get("label")
        if self.ego not in self.agent_of_role.values():
            label = self._images(seq, frame, self.ego, ("label",))["label"]
        out["label"] = label
        return out

    def _images(self, seq: str, frame: dict, agent: str, kinds: Sequence[str]) -> dict:
        """``{kind: image | None}`` of one agent at one frame, from the cache or read (and checked
        together, see :func:`~caml_seg.data.check.read_agent`) and resized."""
        keys = {k: (str(self.root), seq, int(frame["index"]), agent, k, self.clean and k != "label", self.size)
                for k in kinds}
        out = {k: FrameCache.MISS if self.cache is None else self.cache.get(key) for k, key in keys.items()}
        missing = [k for k, img in out.items() if img is FrameCache.MISS]
        if missing:
            for k, img in read_agent(self.reader, seq, frame, agent, missing, clean=self.clean).items():
                if img is not None:
                    img = np.ascontiguousarray(resize(img, self.size, "rgb" if k == "rgb" else "label"))
                if self.cache is not None:
                    self.cache.put(keys[k], img)
                out[k] = img
        return out

    def __getitem__(self, i: int) -> dict | BadFrame:
        seq, frame = self.items[i]
        raw = raw_or_bad(self, i)
        if isinstance(raw, BadFrame):
            return raw
        s = self.size
        inputs: dict[str, dict[str, torch.Tensor]] = {}
        present: dict[str, dict[str, torch.Tensor]] = {}
        for role in self.roles:
            inputs[role], present[role] = {}, {}
            for m in self.modalities:
                img = raw[role, m]
                if m == "rgb":
                    x = np.zeros((3, s, s), np.float32) if img is None else normalize_rgb(img)
                else:
                    x = np.zeros((1, s, s), np.float32) if img is None else depth_to_metres(img, self.depth_kind[role])[None]
                inputs[role][m] = torch.from_numpy(x)
                present[role][m] = torch.tensor(img is not None)
        label = raw["label"]
        if label is None:
            label = np.full((s, s), IGNORE_INDEX, np.uint8)
        label = torch.from_numpy(label.astype(np.int64))
        sample = {
            "inputs": inputs,
            "present": present,
            "label": label,
            "meta": {"sequence": seq, "index": int(frame["index"])},
        }
        if self.aux_labels:
            sample["aux_label"] = {}
            for role in self.roles:
                if self.agent_of_role[role] == self.ego:
                    continue
                own = raw.get((role, "label"))
                own = np.full((s, s), IGNORE_INDEX, np.uint8) if own is None else own
                sample["aux_label"][role] = torch.from_numpy(own.astype(np.int64))
        return sample

    def frame_bytes(self) -> int:
        """Bytes one frame takes in a :class:`FrameCache` (RGB 3 B/px, depth 2, label 1)."""
        per_px = sum(3 if m == "rgb" else 2 for m in self.modalities) * len(self.roles) + 1
        if self.aux_labels:
            per_px += len(self.roles) - 1
        return per_px * self.size * self.size

    def fill_cache(self, threads: int | None = None) -> float:
        """Decode every frame into the attached cache (threads in parallel: PNG decoding and
        resizing release the GIL); returns the seconds it took. Frames already cached are free.

        A bad frame raises its DataError, or with a :class:`SkipLog` is counted there and
        dropped from the dataset."""
        return fill_cache(self, threads)


def fill_cache(ds, threads: int | None = None) -> float:
    """:meth:`SegmentationDataset.fill_cache` of any dataset with its ``cache``, ``skips``,
    ``items``, ``raw(i)`` and ``frame_key(i)`` (also :class:`~caml_seg.data.views.ViewDataset`)."""
    import time
    from concurrent.futures import ThreadPoolExecutor

    if ds.cache is None:
        raise ValueError("no FrameCache attached to this dataset")
    t0 = time.perf_counter()
    threads = threads or os.cpu_count() or 1

    def decode(i: int) -> DataError | None:
        try:
            ds.raw(i)
        except DataError as exc:
            if ds.skips is None:
                raise
            return exc
        return None

    with ThreadPoolExecutor(threads) as pool:
        errors = list(pool.map(decode, range(len(ds)), chunksize=8))
    bad = {i for i, exc in enumerate(errors) if exc is not None}
    for i in sorted(bad):
        ds.skips.add(ds.frame_key(i), errors[i].path, errors[i].message)
    if bad:
        ds.items = [item for i, item in enumerate(ds.items) if i not in bad]
    return time.perf_counter() - t0


class AgentFromOtherFrame(Dataset):
    """``dataset`` with one robot's inputs taken from another frame, half the dataset away.

    A control for collaboration (``caml-seg eval --matrix --control``): a model that uses what
    that robot sees should lose accuracy when it sees the wrong scene; one that does not is
    unchanged. Sample ``i`` holds sample ``i``'s label and other robots' inputs with ``role``'s
    inputs (and presence) from sample ``(i + len // 2) % len``.
    """

    def __init__(self, dataset: SegmentationDataset, role: str):
        if role not in dataset.roles:
            raise ValueError(f"role {role!r} is not among the dataset's roles {dataset.roles}")
        self.dataset, self.role = dataset, role
        self.shift = len(dataset) // 2

    def __len__(self) -> int:
        return len(self.dataset)

    def other(self, i: int) -> int:
        return (i + self.shift) % len(self.dataset)

    def __getitem__(self, i: int) -> dict | BadFrame:
        own, other = self.dataset[i], self.dataset[self.other(i)]
        if isinstance(own, BadFrame):
            return own
        if isinstance(other, BadFrame):  # the frame is left out, as its partner is
            return BadFrame(self.dataset.frame_key(i), other.path, other.message)
        own["inputs"][self.role] = other["inputs"][self.role]
        own["present"][self.role] = other["present"][self.role]
        if self.role in own.get("aux_label", {}):
            own["aux_label"][self.role] = other["aux_label"][self.role]
        return own


class FrameCache:
    """Decoded, resized images shared by every dataset of a run (train and validation split,
    teacher and student stage), so that PNGs are decoded once per run and training steps read
    memory, as ``--cache ram`` does in other trainers. Holds uint8/uint16 arrays at the
    training size; ``max_bytes`` bounds it (images past the budget are decoded each time)."""

    MISS = object()

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self._items: dict = {}
        self._lock = threading.Lock()

    def get(self, key):
        return self._items.get(key, self.MISS)

    def put(self, key, img) -> None:
        n = 0 if img is None else img.nbytes
        with self._lock:
            if key in self._items or self.nbytes + n > self.max_bytes:
                return
            img = None if img is None else img.copy() if not img.flags.owndata else img
            if img is not None:
                img.setflags(write=False)
            self._items[key] = img
            self.nbytes += n

    def fits(self, *datasets: SegmentationDataset) -> bool:
        """True when every frame of ``datasets`` fits in the budget (an upper bound: frames
        shared between datasets are counted for each)."""
        return sum(len(d) * d.frame_bytes() for d in datasets) <= self.max_bytes

    def __len__(self) -> int:
        return len(self._items)


def collate(samples: Sequence[dict | BadFrame]) -> dict:
    """Stack samples into a batch of the same structure (tensors gain a leading batch axis).

    :class:`BadFrame` s are left out and listed in ``batch["skipped"]`` (see :func:`take_skips`);
    when every sample is bad the batch holds only that list (``label`` is None)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    skipped = [s for s in samples if isinstance(s, BadFrame)]
    samples = [s for s in samples if not isinstance(s, BadFrame)]
    if not samples:
        return {"inputs": {}, "present": {}, "label": None, "meta": {"sequence": [], "index": torch.zeros(0, dtype=torch.long)},
                "skipped": skipped}
    first = samples[0]
    batch = {
        "inputs": {
            r: {m: torch.stack([s["inputs"][r][m] for s in samples]) for m in first["inputs"][r]}
            for r in first["inputs"]
        },
        "present": {
            r: {m: torch.stack([s["present"][r][m] for s in samples]) for m in first["present"][r]}
            for r in first["present"]
        },
        "label": torch.stack([s["label"] for s in samples]),
        "meta": {
            "sequence": [s["meta"]["sequence"] for s in samples],
            "index": torch.tensor([s["meta"]["index"] for s in samples]),
        },
        "skipped": skipped,
    }
    if "aux_label" in first:
        batch["aux_label"] = {r: torch.stack([s["aux_label"][r] for s in samples]) for r in first["aux_label"]}
    return batch

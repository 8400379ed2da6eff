"""Pretraining's dataset: every labelled image of the chosen robots' views, each with its own labels.

:class:`ViewDataset` is a dataset of *views*, not of robot pairs: one sample per labelled image of
one robot (a role in ``views``) at one frame, over one or more datasets that share a class table.
Its samples have :class:`~caml_seg.data.torch_dataset.SegmentationDataset`'s layout, with the one
role :data:`VIEW` (whichever robot took the image)::

    {"inputs":  {"view": {modality: (3,S,S) ImageNet-normalised RGB | (1,S,S) depth in metres}},
     "present": {"view": {modality: True}},
     "label":   (S,S) int64, the view's own labels (255 = ignore),
     "meta":    {"sequence": "<dataset>/<sequence>/<agent>", "index": frame}}

so that the training engine's loaders, :func:`~caml_seg.data.augment.augment` and
:func:`~caml_seg.data.loaders.to_device` take them as they are. Images are read lazily, checked as
training reads them (:func:`~caml_seg.data.check.read_agent`) and resized as training resizes them;
with a :class:`~caml_seg.data.torch_dataset.FrameCache` they are decoded once, as in training. A
bad image raises a DataError naming the file, or with a SkipLog is counted and left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from caml_seg.core.errors import DataError, UsageError
from caml_seg.data.check import read_agent
from caml_seg.data.format import INFO_FILE, MODALITIES, ROLES, DatasetReader, depth_to_metres
from caml_seg.data.torch_dataset import (
    BadFrame,
    FrameCache,
    SkipLog,
    fill_cache,
    normalize_rgb,
    raw_or_bad,
    resize,
)

#: the one role key of a ViewDataset's samples
VIEW = "view"


class ViewDataset(Dataset):
    """Every labelled ``modality`` image of the robots ``views`` (roles) in the datasets ``roots``,
    at ``size``² (see the module docstring). ``class_names`` is the shared class table."""

    def __init__(self, roots: Sequence[str | Path], modality: str, views: Sequence[str], size: int,
                 clean: bool = False, cache: FrameCache | None = None, skips: SkipLog | None = None):
        if modality not in MODALITIES:
            raise UsageError(f"modality must be one of {', '.join(MODALITIES)} (got {modality!r})")
        unknown = [v for v in views if v not in ROLES]
        if unknown or not views:
            raise UsageError(f"views must be a non-empty subset of {list(ROLES)} (got {list(views)})")
        if not roots:
            raise UsageError("no dataset to read views from")
        self.modality, self.views, self.size, self.clean = modality, tuple(views), int(size), bool(clean)
        self.cache, self.skips = cache, skips
        self.cached = False  # True once fill_cache() has decoded every image (loaders then need no workers)
        self.readers: list[DatasetReader] = []
        self.root = Path(roots[0])
        self.class_names: list[str] | None = None
        #: (reader index, sequence, frame, agent name, how its depth reads as metres)
        self.items: list[tuple[int, str, dict, str, str]] = []
        for root in roots:
            reader = DatasetReader(root, skip_bad=skips is not None)
            info = reader.info
            if self.class_names is None:
                self.class_names = info.class_names
            elif info.class_names != self.class_names:
                raise DataError(Path(root) / INFO_FILE, f"class table {info.class_names} differs from the first "
                                f"dataset's {self.class_names}: pretraining needs one class table")
            agents = []
            for role in self.views:
                try:
                    agent = info.agent(role)
                except KeyError:
                    continue  # this dataset has no such robot
                if modality in agent.modalities:
                    agents.append((agent.name, agent.depth))
            n = len(self.readers)
            self.readers.append(reader)
            for seq in info.sequences:
                for frame in reader.frames(seq):
                    for name, depth in agents:
                        entry = frame["agents"].get(name)
                        if entry is None or not all(
                                reader.path(seq, name, kind, entry["file"], clean and kind != "label").exists()
                                for kind in (modality, "label")):
                            continue
                        self.items.append((n, seq, frame, name, depth))
            for exc in reader.skipped:  # frames.jsonl lines that are not valid (skip_bad only)
                skips.add((str(exc.path), exc.message), exc.path, exc.message)
        if not self.items:
            raise DataError(self.root, f"no labelled {modality} images of the views {list(self.views)} to pretrain on")

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def __len__(self) -> int:
        return len(self.items)

    def frame_key(self, i: int) -> tuple:
        """What identifies image ``i`` in a SkipLog."""
        n, seq, frame, agent, _ = self.items[i]
        return str(self.readers[n].root), seq, int(frame["index"]), agent

    def frame_bytes(self) -> int:
        """Bytes one image and its label take in a FrameCache."""
        return (3 if self.modality == "rgb" else 2) * self.size**2 + self.size**2

    def raw(self, i: int) -> dict:
        """Image ``i`` and its labels, decoded, checked and resized: ``{modality: uint8 RGB (S,S,3) |
        uint16 depth (S,S), "label": uint8 (S,S)}`` (the cache's keys are SegmentationDataset's)."""
        n, seq, frame, agent, _ = self.items[i]
        reader = self.readers[n]
        kinds = (self.modality, "label")
        keys = {k: (str(reader.root), seq, int(frame["index"]), agent, k, self.clean and k != "label", self.size)
                for k in kinds}
        out = {k: FrameCache.MISS if self.cache is None else self.cache.get(key) for k, key in keys.items()}
        missing = [k for k, img in out.items() if img is FrameCache.MISS]
        if missing:
            for k, img in read_agent(reader, seq, frame, agent, missing, clean=self.clean).items():
                if img is None:
                    raise DataError(reader.path(seq, agent, k, frame["agents"][agent]["file"], self.clean and k != "label"),
                                    "missing: the image was there when the dataset was listed")
                img = np.ascontiguousarray(resize(img, self.size, "rgb" if k == "rgb" else "label"))
                if self.cache is not None:
                    self.cache.put(keys[k], img)
                out[k] = img
        return out

    def fill_cache(self, threads: int | None = None) -> float:
        """Decode every image into the cache (see SegmentationDataset.fill_cache); the seconds it took."""
        return fill_cache(self, threads)

    def __getitem__(self, i: int) -> dict | BadFrame:
        n, seq, frame, agent, depth = self.items[i]
        raw = raw_or_bad(self, i)
        if isinstance(raw, BadFrame):
            return raw
        img = raw[self.modality]
        x = normalize_rgb(img) if self.modality == "rgb" else depth_to_metres(img, depth)[None]
        label = raw["label"]
        return {
            "inputs": {VIEW: {self.modality: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))}},
            "present": {VIEW: {self.modality: torch.tensor(True)}},
            "label": torch.from_numpy(label.astype(np.int64)),
            "meta": {"sequence": f"{self.readers[n].root.name}/{seq}/{agent}", "index": int(frame["index"])},
        }

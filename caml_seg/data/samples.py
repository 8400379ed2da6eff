"""The parts of a model-ready sample that need no torch: ImageNet standardisation of RGB, resizing
by modality, agent names to roles, and the bad-frame log of ``--skip-bad``. The viewer
(``caml-seg view``) streams frames prepared as training prepares them without importing torch;
:mod:`caml_seg.data.torch_dataset` builds its samples from these."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np

from caml_seg.core.errors import UsageError
from caml_seg.data.format import DatasetReader

RGB_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
RGB_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def normalize_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) → float32 (3, H, W), ImageNet-standardised."""
    x = (rgb.astype(np.float32) / 255.0 - RGB_MEAN) / RGB_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def resize(img: np.ndarray, size: int, kind: str) -> np.ndarray:
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    if kind == "rgb":
        interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    else:
        interp = cv2.INTER_NEAREST_EXACT
    return cv2.resize(img, (size, size), interpolation=interp)


def resolve_roles(reader: DatasetReader, names_or_roles: Sequence[str]) -> list[str]:
    """Map agent names or roles (``--agents``) to roles, checking they exist in the dataset."""
    roles = []
    for n in names_or_roles:
        try:
            roles.append(reader.info.agent(n).role)
        except KeyError:
            known = [f"{a.name} ({a.role})" for a in reader.info.agents]
            raise UsageError(f"no agent or role {n!r} in {reader.root}; it has {', '.join(known)}") from None
    return roles


class BadFrame(NamedTuple):
    """A frame whose files are bad, in place of its sample (see the module docstring)."""

    key: tuple  # the frame: (root, sequence, index)
    path: str
    message: str


class SkipLog:
    """Frames skipped for bad data (``--skip-bad``): each frame once, with the first reason,
    however many epochs, datasets or loader workers met it."""

    def __init__(self):
        self.frames: dict = {}  # key → (path, message)

    def add(self, key, path, message: str) -> None:
        self.frames.setdefault(key, (str(path), message))

    def __len__(self) -> int:
        return len(self.frames)

    def __contains__(self, key) -> bool:
        return key in self.frames

    def report(self, limit: int = 5) -> str:
        """``skipped N frames: <file>: <why>`` with the first ``limit`` listed, one a line."""
        if not self.frames:
            return "skipped no frames"
        n = len(self.frames)
        lines = [f"skipped {n} frame{'s' if n != 1 else ''} with bad data (--skip-bad):"]
        lines += [f"  {path}: {message}" for path, message in list(self.frames.values())[:limit]]
        if n > limit:
            lines.append(f"  ... and {n - limit} more")
        return "\n".join(lines)

"""Checkpoints: plain dicts (``torch.load(weights_only=True)`` works), written atomically.

A checkpoint holds ``format``, ``version``, ``build`` (the arguments of ``build_model``),
``inputs`` ([[role, modality], ...]), ``classes`` ([{id, name, color}, ...]), ``size`` (the
square input side it was trained at), ``epoch``, ``val_miou``, ``state_dict`` and, for the
*last* checkpoints used by ``--resume``, ``optimizer``/``scheduler``/``scaler`` states.
"""

from __future__ import annotations

import os
from pathlib import Path

FORMAT = "caml-seg-checkpoint"
VERSION = 1


def save_checkpoint(obj: dict, path: str | Path) -> None:
    """``torch.save`` to a temporary file in the same folder, then rename over ``path``."""
    import torch

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save({"format": FORMAT, "version": VERSION, **obj}, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict at ``path`` (a .pt file, or a run folder → its student.pt)."""
    import torch

    from caml_seg.errors import DataError

    path = Path(path)
    if path.is_dir():
        path = path / "student.pt"
    if not path.is_file():
        raise DataError(path, "checkpoint not found (give a run folder or a .pt file)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a corrupt file is the user's data problem
        raise DataError(path, f"cannot be read as a caml-seg checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise DataError(path, "is not a caml-seg checkpoint (no 'format': 'caml-seg-checkpoint')")
    if ckpt.get("version", 0) > VERSION:
        raise DataError(path, f"checkpoint version {ckpt['version']} is newer than this caml-seg ({VERSION})")
    ckpt["path"] = str(path)
    return ckpt


def load_checkpoint(path_or_run_dir, device="cpu"):
    """``(model, info)`` from a run folder (its deployed student) or a teacher/student .pt file.

    ``model`` is in eval mode on ``device``; ``info`` holds ``variant``, ``stage``, ``classes``,
    ``num_classes``, ``size``, ``inputs`` ([(role, modality)]), ``epoch``, ``val_miou``, ``path``.
    """
    from caml_seg.errors import DataError
    from caml_seg.models import build_model

    ckpt = read_checkpoint(path_or_run_dir)
    model = build_model(**ckpt["build"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise DataError(ckpt["path"], f"weights do not fit the model they describe ({exc})") from None
    model.to(device).eval()
    info = {
        "variant": ckpt["build"]["variant"],
        "stage": ckpt["build"]["stage"],
        "classes": ckpt["classes"],
        "num_classes": ckpt["build"]["num_classes"],
        "size": ckpt["size"],
        "inputs": [tuple(x) for x in ckpt["inputs"]],
        "epoch": ckpt.get("epoch"),
        "val_miou": ckpt.get("val_miou"),
        "path": ckpt["path"],
        "build": dict(ckpt["build"]),
    }
    return model, info

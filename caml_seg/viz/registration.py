"""A PNG strip of one frame's registration (``register_aerial=ground_plane``): ground RGB | drone
RGB | the drone's RGB warped into the ground view | its label warped | the ground label, at the
training size (scripts/registration_figure.py writes docs/registration.png with it)."""

from __future__ import annotations

import numpy as np

from caml_seg.core.errors import UsageError
from caml_seg.data.check import read_agent
from caml_seg.data.format import DatasetReader
from caml_seg.data.register import ground_plane_z, register_views
from caml_seg.data.samples import resize
from caml_seg.viz import strips as st


def registration_strip(root, sequence: str, index: int, size: int = 96, tile: int = 192) -> tuple[np.ndarray, dict]:
    """The strip image of frame ``index`` of ``sequence`` and its numbers: the share of the ground
    robot's labelled pixels that are registered, and among those whose ground and warped drone
    labels are both known, the share on which they agree."""
    reader = DatasetReader(root)
    info = reader.info
    frame = next((f for f in reader.frames(sequence) if int(f["index"]) == int(index)), None)
    if frame is None:
        raise UsageError(f"{sequence} of {reader.root} has no frame {index}")
    ego = info.ego
    other = next(a.name for a in info.agents if a.name != ego)
    missing = [a for a in (ego, other) if a not in frame["agents"]]
    if missing:
        raise UsageError(f"frame {index} of {sequence} in {reader.root} has no {' or '.join(missing)}: pick another")
    kinds = ("rgb", "depth", "label")
    g = {k: None if v is None else resize(v, size, k) for k, v in read_agent(reader, sequence, frame, ego, kinds).items()}
    a = {k: None if v is None else resize(v, size, k) for k, v in read_agent(reader, sequence, frame, other, kinds).items()}
    w = register_views(a, frame["agents"][ego], frame["agents"][other], ground_plane_z(info, reader.root), size, info.meta)
    lut = st.palette(info.classes)
    tiles = [(f"{ego} rgb", g["rgb"]), (f"{other} rgb", a["rgb"]), (f"{other} rgb, warped", w["rgb"])]
    numbers = {}
    if w.get("label") is not None:
        tiles.append((f"{other} label, warped", st.colorize(w["label"], lut)))
    if g.get("label") is not None:
        tiles.append((f"{ego} label", st.colorize(g["label"], lut)))
        both = (g["label"] != 255) & (w["label"] != 255) if w.get("label") is not None else None
        valid = register_views({"label": np.zeros((size, size), np.uint8)}, frame["agents"][ego], frame["agents"][other],
                               ground_plane_z(info), size, info.meta)["label"] != 255
        numbers["registered"] = float((valid & (g["label"] != 255)).sum() / max(1, (g["label"] != 255).sum()))
        if both is not None and both.any():
            numbers["agree"] = float((g["label"][both] == w["label"][both]).mean())
    shown = set()
    for img in (g.get("label"), w.get("label")):
        if img is not None:
            shown.update(np.unique(img).tolist())
    legend = [c for c in info.classes if c["id"] in shown] or info.classes
    caption = f"{info.name} {sequence} frame {index}: drone warped into the ground camera through the plane z = " \
              f"{ground_plane_z(info):g} m"
    return st.render_strip(tiles, legend, tile=tile, caption=caption), numbers

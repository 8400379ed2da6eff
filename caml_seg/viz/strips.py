"""The viewer's overlays as PNG strips for docs and papers: input | GT | each model | errors, and a
class legend underneath. Drawn with OpenCV (fast enough to write one per frame)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from caml_seg.data.format import IGNORE_INDEX, encode_png, write_bytes_atomic
from caml_seg.viz.geometry import UNLABELED, WRONG

FONT = cv2.FONT_HERSHEY_SIMPLEX
BACKGROUND = (255, 255, 255)
TEXT = (20, 20, 20)
WRONG_COLOR = (255, 0, 64)
UNLABELED_COLOR = (90, 90, 90)


def palette(classes: Sequence[dict]) -> np.ndarray:
    """(256, 3) uint8 lookup table: class id → colour; ignore and unknown ids are black."""
    lut = np.zeros((256, 3), np.uint8)
    for c in classes:
        lut[int(c["id"])] = [int(x) for x in c["color"]]
    lut[IGNORE_INDEX] = 0
    return lut


def colorize(label: np.ndarray, lut: np.ndarray) -> np.ndarray:
    return lut[label]


def error_tile(rgb: np.ndarray | None, error: np.ndarray) -> np.ndarray:
    """Wrong pixels in red, unlabeled in grey, over the dimmed grey input (or black)."""
    if rgb is None:
        out = np.zeros((*error.shape, 3), np.uint8)
    else:
        grey = (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) * 0.45).astype(np.uint8)
        out = np.repeat(grey[..., None], 3, axis=2)
    out[error == WRONG] = WRONG_COLOR
    out[error == UNLABELED] = UNLABELED_COLOR
    return out


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float) -> None:
    cv2.putText(img, text, org, FONT, scale, TEXT, 1, cv2.LINE_AA)


def _fit(text: str, width: int, scale: float) -> str:
    """``text``, cut short with '..' when it is wider than ``width`` pixels."""
    def fits(t: str) -> bool:
        return cv2.getTextSize(t, FONT, scale, 1)[0][0] <= width - 6

    if fits(text):
        return text
    while len(text) > 1 and not fits(text + ".."):
        text = text[:-1]
    return text + ".."


def legend(classes: Sequence[dict], width: int, scale: float = 0.45) -> np.ndarray:
    """Colour swatches with class names, wrapped into rows ``width`` pixels wide."""
    (_, th), _ = cv2.getTextSize("Ag", FONT, scale, 1)
    sw, pad, row_h = th + 4, 8, th + 14
    items = [(tuple(int(x) for x in c["color"]), str(c["name"])) for c in classes]
    rows: list[list] = [[]]
    x = pad
    for color, name in items:
        w = sw + 4 + cv2.getTextSize(name, FONT, scale, 1)[0][0] + 2 * pad
        if rows[-1] and x + w > width:
            rows.append([])
            x = pad
        rows[-1].append((x, color, name))
        x += w
    img = np.full((row_h * len(rows) + pad, width, 3), BACKGROUND, np.uint8)
    for r, row in enumerate(rows):
        y = pad + r * row_h
        for x0, color, name in row:
            cv2.rectangle(img, (x0, y), (x0 + sw, y + sw), color, -1)
            cv2.rectangle(img, (x0, y), (x0 + sw, y + sw), TEXT, 1)
            _text(img, name, (x0 + sw + 4, y + sw - 3), scale)
    return img


def render_strip(tiles: Sequence[tuple[str, np.ndarray]], classes: Sequence[dict], tile: int = 192,
                 caption: str | None = None) -> np.ndarray:
    """One row of titled tiles (each RGB uint8, shown ``tile`` pixels high), then the legend of
    ``classes`` (the caller passes those that appear)."""
    scale = 0.5
    (_, th), _ = cv2.getTextSize("Ag", FONT, scale, 1)
    title_h, gap = th + 12, 4
    scaled = []
    for title, img in tiles:
        h, w = img.shape[:2]
        tw = max(1, round(w * tile / h))
        scaled.append((title, cv2.resize(img, (tw, tile), interpolation=cv2.INTER_NEAREST)))
    width = sum(img.shape[1] for _, img in scaled) + gap * (len(scaled) + 1)
    cap_h = title_h if caption else 0
    row = np.full((cap_h + title_h + tile + gap, width, 3), BACKGROUND, np.uint8)
    if caption:
        _text(row, _fit(caption, width, scale), (gap, th + 6), scale)
    x = gap
    for title, img in scaled:
        _text(row, _fit(title, img.shape[1], scale), (x + 2, cap_h + th + 5), scale)
        row[cap_h + title_h:cap_h + title_h + tile, x:x + img.shape[1]] = img
        x += img.shape[1] + gap
    return np.concatenate([row, legend(classes, width)], axis=0)


def write_png(path: str | Path, image: np.ndarray) -> None:
    write_bytes_atomic(Path(path), encode_png(image))

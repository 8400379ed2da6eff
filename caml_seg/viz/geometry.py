"""Depth back-projection and the per-pixel maps the viewer shows next to a prediction."""

from __future__ import annotations

import numpy as np

from caml_seg.data.format import IGNORE_INDEX

#: Error-map classes (their own annotation context, see entities.log_error_classes).
CORRECT, WRONG, UNLABELED = 0, 1, 2


def backproject(depth_m: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, stride: int = 1):
    """World points of the valid depth pixels on a ``stride`` grid, and their (rows, cols).

    Depth is planar z (along the optical axis), OpenCV camera axes (x right, y down, z forward):
    a pixel (u, v) at depth z is the camera point ((u - cx) z / fx, (v - cy) z / fy, z).
    """
    d = depth_m[::stride, ::stride]
    rows, cols = np.nonzero(d > 0)
    z = d[rows, cols].astype(np.float64)
    v = rows * stride
    u = cols * stride
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) * z / fy
    x = ((u - cx) * z - skew * y) / fx
    cam = np.stack([x, y, z], axis=1)
    T = np.asarray(T_world_cam, dtype=np.float64)
    world = cam @ T[:3, :3].T + T[:3, 3]
    return world.astype(np.float32), (v, u)


def error_map(pred: np.ndarray, label: np.ndarray) -> np.ndarray:
    """uint8 map: CORRECT where pred == label, WRONG where not, UNLABELED where label is ignore."""
    out = np.where(pred == label, CORRECT, WRONG).astype(np.uint8)
    out[label == IGNORE_INDEX] = UNLABELED
    return out



def confusion_counts(pred: np.ndarray, label: np.ndarray, num_classes: int) -> np.ndarray:
    """(num_classes, num_classes) int64 counts, rows = truth, ignore pixels skipped: the same
    matrix ``caml_seg.metrics.ConfusionMatrix`` accumulates, counted with numpy because torch's
    small parallel ops cost tens of milliseconds per frame on a busy 2-core machine."""
    k = num_classes
    valid = label < k  # 255 = ignore; other ids outside the table are check-data's business
    idx = label[valid].astype(np.int64) * k + pred[valid].astype(np.int64)
    return np.bincount(idx, minlength=k * k).reshape(k, k)

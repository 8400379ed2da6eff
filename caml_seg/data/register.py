"""Pose-aware registration of the drone's view into the ground (ego) camera (``register_aerial``).

With ``register_aerial=ground_plane`` every non-ego robot's images are warped into the ego
camera's pixel grid by the homography that the world's ground plane induces between the two
cameras, from the frame's ``K`` and ``T_world_cam`` alone (no depth at test time). Then an ego
pixel and the drone pixel at the same place show the same point of the floor, so a fusion that
only combines what lies in the same cell (``models.fusion.AgentFusion``) can combine the two
views of it.

The geometry. A point ``(x, y, z0)`` of the plane ``z = z0`` (world z up) projects into a camera
with intrinsics ``K`` and camera→world pose ``(R, C)`` (OpenCV axes) as
``K Rᵀ ((x, y, z0) − C) = M (x, y, 1)`` with ``M = K Rᵀ [e_x | e_y | (0, 0, z0) − C]``, so ego pixels
go to aerial pixels by ``H = M_aerial · M_ego⁻¹``. With ``s = M_ego⁻¹ (u, v, 1)``, ``s[2]`` is
1 / the ego camera's depth of the plane point, and ``(H (u, v, 1))[2]`` the aerial depth over the
ego depth: an ego pixel is *valid* when both are positive (its ray meets the plane in front of
the ego camera, below the horizon, and the point is in front of the drone) and the point falls
inside the drone image. Invalid pixels are 0 in RGB and depth and 255 (ignore) in labels.

Limits: only what lies on the plane is registered. Anything above it (walls, furniture, people,
the drone's view of a table top) is drawn where its ray would have met the floor, i.e. smeared
away from the drone along its lines of sight; the upper part of the ego image (above the
horizon) gets nothing; and the drone must see the plane where the ego robot does. The drone's
depth is warped as it is (its own z-depth, not the ego camera's).

The images are registered at the training size: each robot's ``K`` is scaled from its native
image size to ``size`` as :func:`caml_seg.data.torch_dataset.resize` resizes (pixel centres at
integer coordinates, :func:`scale_intrinsics`).

The plane is a property of the dataset (:func:`ground_plane_z`): ``meta.ground_plane_z`` when
``dataset.json`` records one, else, for the sim_worlds worlds, :data:`sim_worlds.classes.GROUND_PLANE_Z`.
Data without a shared world frame or a known plane (CoPeD) is refused with a UsageError.

Torch-free (numpy and OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from caml_seg.errors import UsageError

#: the values of the ``register_aerial`` config key
REGISTER_MODES = ("none", "ground_plane")
#: what an invalid (unregistered) pixel holds, per image kind
FILL = {"rgb": 0, "depth": 0, "label": 255}


def check_mode(mode: str) -> str:
    if mode not in REGISTER_MODES:
        raise UsageError(f"register_aerial must be one of {', '.join(REGISTER_MODES)} (got {mode!r})")
    return mode


def ground_plane_z(info, root: str | Path = "") -> float:
    """World z (m) of the ground plane of the dataset described by ``info`` (a
    :class:`~caml_seg.data.format.DatasetInfo`); a UsageError naming the dataset when it has no
    shared world frame or no known plane."""
    where = f"{root} (dataset {info.name!r}, source {info.source!r})" if root else f"dataset {info.name!r} (source {info.source!r})"
    if info.source != "synthetic":
        raise UsageError(f"register_aerial=ground_plane needs both robots' poses in one world frame and a known "
                         f"ground plane; {where} has neither (CoPeD's robots each have their own odometry origin "
                         "and the floor's height is not recorded): use register_aerial=none")
    z = info.meta.get("ground_plane_z")
    if isinstance(z, (int, float)) and not isinstance(z, bool) and np.isfinite(z):
        return float(z)
    from sim_worlds.classes import GROUND_PLANE_Z

    world = info.meta.get("world")
    if info.meta.get("generator") == "sim_worlds" and world in GROUND_PLANE_Z:
        return float(GROUND_PLANE_Z[world])
    raise UsageError(f"register_aerial=ground_plane: {where} records no ground plane (dataset.json meta.ground_plane_z) "
                     f"and is not a sim_worlds world ({', '.join(GROUND_PLANE_Z)}): use register_aerial=none")


def scale_intrinsics(K, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """K for an image resized from ``src_wh`` to ``dst_wh`` (pixel centres at integer coordinates:
    x_dst = (x_src + ½)·s − ½, as ``cv2.resize`` and ``INTER_NEAREST_EXACT`` map them)."""
    sx, sy = dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def native_wh(K, meta: dict | None = None) -> tuple[int, int]:
    """(width, height) of a robot's images on disk: ``meta.size`` of a synthetic dataset when
    recorded (check-data holds the images to it), else from the principal point, (2c + 1)."""
    size = (meta or {}).get("size")
    if isinstance(size, int) and not isinstance(size, bool) and size > 0:
        return size, size
    K = np.asarray(K, dtype=np.float64)
    return int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1))


def plane_to_image(K, T_world_cam, plane_z: float) -> np.ndarray:
    """3×3 ``M``: plane point ``(x, y, 1)`` of ``z = plane_z`` → homogeneous pixel (times depth)."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    R, C = T[:3, :3], T[:3, 3]
    B = np.column_stack([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], np.array([0.0, 0.0, plane_z]) - C])
    return np.asarray(K, dtype=np.float64) @ R.T @ B


def plane_homography(K_ego, T_ego, K_other, T_other, plane_z: float) -> np.ndarray | None:
    """``H`` (3×3) mapping ego pixels to the other camera's pixels for points of the plane
    ``z = plane_z``; None when the ego camera lies in the plane (no homography)."""
    M_ego = plane_to_image(K_ego, T_ego, plane_z)
    if abs(np.linalg.det(M_ego)) < 1e-12 * max(1.0, np.abs(M_ego).max() ** 3):
        return None
    return plane_to_image(K_other, T_other, plane_z) @ np.linalg.inv(M_ego)


@dataclass
class PlaneWarp:
    """A plane-induced warp of one image into the ego grid: ``H`` (ego → source pixel) and the
    ego pixels it registers (``valid``, (h, w) bool)."""

    H: np.ndarray
    valid: np.ndarray
    src_wh: tuple[int, int]

    def apply(self, img: np.ndarray, kind: str) -> np.ndarray:
        """``img`` (the source camera's, of ``src_wh``) in the ego grid: bilinear for ``rgb``,
        nearest for ``depth``/``label``; invalid pixels :data:`FILL`."""
        if (img.shape[1], img.shape[0]) != tuple(self.src_wh):
            raise ValueError(f"image is {img.shape[1]}x{img.shape[0]}, the warp was made for {self.src_wh}")
        h, w = self.valid.shape
        interp = cv2.INTER_LINEAR if kind == "rgb" else cv2.INTER_NEAREST
        out = cv2.warpPerspective(img, self.H, (w, h), flags=interp | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)
        out[~self.valid] = FILL[kind]
        return out


def plane_warp(K_ego, T_ego, K_other, T_other, plane_z: float, dst_wh: tuple[int, int],
               src_wh: tuple[int, int]) -> PlaneWarp:
    """The warp of the other camera's ``src_wh`` image into the ego camera's ``dst_wh`` grid
    through the plane ``z = plane_z`` (see the module docstring for which pixels are valid)."""
    w, h = dst_wh
    H = plane_homography(K_ego, T_ego, K_other, T_other, plane_z)
    if H is None:
        return PlaneWarp(np.eye(3), np.zeros((h, w), bool), tuple(src_wh))
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    p = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    s = np.linalg.solve(plane_to_image(K_ego, T_ego, plane_z), p)  # (x, y, 1) / ego depth
    q = H @ p
    ok = (s[2] > 0) & (q[2] > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        qx, qy = q[0] / q[2], q[1] / q[2]
    sw, sh = src_wh
    ok &= (qx > -0.5) & (qx < sw - 0.5) & (qy > -0.5) & (qy < sh - 0.5)
    return PlaneWarp(H, ok.reshape(h, w), tuple(src_wh))


def register_views(images: dict, ego_entry: dict | None, other_entry: dict, plane_z: float, size: int,
                   meta: dict | None = None) -> dict:
    """One robot's images at the training ``size`` (``{kind: array | None}``, kinds rgb, depth,
    label) warped into the ego camera's ``size``² grid, from the two robots' frames.jsonl entries
    (``K``, ``T_world_cam`` of their native images, scaled here). Without the ego robot at the
    frame (``ego_entry`` None) nothing can be registered: every image becomes None (absent)."""
    if ego_entry is None:
        return {k: None for k in images}
    K_ego = scale_intrinsics(ego_entry["K"], native_wh(ego_entry["K"], meta), (size, size))
    K_other = scale_intrinsics(other_entry["K"], native_wh(other_entry["K"], meta), (size, size))
    warp = plane_warp(K_ego, ego_entry["T_world_cam"], K_other, other_entry["T_world_cam"], plane_z,
                      (size, size), (size, size))
    return {k: None if img is None else warp.apply(img, k) for k, img in images.items()}

"""Composable props (dm_control-composer style entities): each adds its parts to a Scene at a pose.

A prop is built in its own frame (x forward, y left, z up, origin on the ground at its centre)
and placed at ``(x, y, yaw)`` on ground height ``z0``. Sizes and colours come from ``rng``.
"""

from __future__ import annotations

import math

import numpy as np

from sim_worlds.classes import CLASS_ID
from sim_worlds.scene import Mesh, Part, Scene, quat_mul, yaw_quat
from sim_worlds.textures import jitter_color

_PITCH90 = [math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]  # +z → +x (cylinder lying along x)
_ROLL90 = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]  # +z → −y (cylinder lying along y)


class Placer:
    """Adds parts given in a prop's local frame."""

    def __init__(self, scene: Scene, x: float, y: float, yaw: float, z0: float = 0.0):
        self.scene, self.x, self.y, self.yaw, self.z0 = scene, x, y, yaw, z0
        self.c, self.s = math.cos(yaw), math.sin(yaw)

    def _world(self, p):
        lx, ly, lz = p
        return (self.x + self.c * lx - self.s * ly, self.y + self.s * lx + self.c * ly, self.z0 + lz)

    def part(self, cls, type_, size, pos, local_quat=(1, 0, 0, 0), material=None, rgba=None, mesh=None):
        q = quat_mul(yaw_quat(self.yaw), list(local_quat))
        return self.scene.add(Part(cls, type_, tuple(size), self._world(pos), tuple(q), material, rgba, mesh))

    def box(self, cls, pos, half, yaw=0.0, material=None, rgba=None):
        return self.part(cls, "box", half, pos, yaw_quat(yaw), material, rgba)


def _rgba(rgb, a=1.0):
    return (*rgb, a)


# --------------------------------------------------------------------------- indoor props


def table(scene, rng, x, y, yaw, length, depth, height, top_mat, leg_rgb, z0=0.0) -> None:
    p = Placer(scene, x, y, yaw, z0)
    f = CLASS_ID["furniture"]
    th = 0.03
    p.box(f, (0, 0, height - th), (length / 2, depth / 2, th), material=top_mat)
    lx, ly = length / 2 - 0.05, depth / 2 - 0.05
    for sx in (-1, 1):
        for sy in (-1, 1):
            p.box(f, (sx * lx, sy * ly, (height - 2 * th) / 2), (0.025, 0.025, (height - 2 * th) / 2), rgba=_rgba(leg_rgb))
    if rng.random() < 0.5:  # a lower shelf, as on lab benches
        p.box(f, (0, 0, 0.18), (lx, ly, 0.015), rgba=_rgba(leg_rgb))


def chair(scene, rng, x, y, yaw, seat_rgb, frame_rgb, z0=0.0) -> None:
    p = Placer(scene, x, y, yaw, z0)
    f = CLASS_ID["furniture"]
    h = rng.uniform(0.42, 0.5)
    p.box(f, (0, 0, h), (0.22, 0.22, 0.03), rgba=_rgba(seat_rgb))
    p.box(f, (-0.2, 0, h + 0.27), (0.025, 0.2, 0.22), rgba=_rgba(seat_rgb))
    if rng.random() < 0.5:  # office chair: post on a star base
        p.part(f, "cylinder", (0.025, h / 2), (0, 0, h / 2), rgba=_rgba(frame_rgb))
        for k in range(5):
            a = 2 * math.pi * k / 5
            p.box(f, (0.13 * math.cos(a), 0.13 * math.sin(a), 0.03), (0.14, 0.02, 0.02), yaw=a, rgba=_rgba(frame_rgb))
    else:
        for sx in (-1, 1):
            for sy in (-1, 1):
                p.box(f, (sx * 0.19, sy * 0.19, h / 2), (0.015, 0.015, h / 2), rgba=_rgba(frame_rgb))


def shelf(scene, rng, x, y, yaw, width, depth, height, mat, box_mats) -> None:
    """Open shelving unit with its back to local −x; objects on some boards."""
    p = Placer(scene, x, y, yaw)
    f, o = CLASS_ID["furniture"], CLASS_ID["object"]
    t = 0.02
    for sy in (-1, 1):
        p.box(f, (0, sy * (width / 2 - t), height / 2), (depth / 2, t, height / 2), material=mat)
    p.box(f, (-depth / 2 + t / 2, 0, height / 2), (t / 2, width / 2, height / 2), material=mat)
    n = int(rng.integers(4, 6))
    for k in range(n):
        z = 0.08 + k * (height - 0.1) / (n - 1)
        p.box(f, (0, 0, z), (depth / 2, width / 2 - t, t / 2), material=mat)
        if k < n - 1:
            yy = -width / 2 + 0.1
            while yy < width / 2 - 0.15:
                w = rng.uniform(0.08, 0.2)
                h = rng.uniform(0.08, min(0.28, (height - 0.1) / (n - 1) - 0.04))
                if rng.random() < 0.75 and yy + w < width / 2 - 0.05:
                    p.box(o, (rng.uniform(-0.05, 0.05), yy + w / 2, z + t / 2 + h / 2),
                          (depth / 2 * rng.uniform(0.5, 0.9), w / 2, h / 2), material=box_mats[int(rng.integers(len(box_mats)))])
                yy += w + rng.uniform(0.02, 0.1)


def crate(scene, rng, x, y, yaw, mat, z0=0.0, stack=True) -> float:
    """A box (cardboard, plastic crate) possibly with another on top; returns its top height."""
    p = Placer(scene, x, y, yaw, z0)
    o = CLASS_ID["object"]
    hx, hy, hz = rng.uniform(0.15, 0.35), rng.uniform(0.15, 0.3), rng.uniform(0.12, 0.3)
    p.box(o, (0, 0, hz), (hx, hy, hz), material=mat)
    top = 2 * hz
    if stack and rng.random() < 0.4:
        h2 = rng.uniform(0.1, 0.22)
        p.box(o, (rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), top + h2), (hx * 0.8, hy * 0.8, h2),
              yaw=rng.uniform(-0.3, 0.3), material=mat)
        top += 2 * h2
    return top


def monitor(scene, rng, x, y, yaw, z0) -> None:
    p = Placer(scene, x, y, yaw, z0)
    o = CLASS_ID["object"]
    w, h = rng.uniform(0.22, 0.32), rng.uniform(0.15, 0.2)
    dark = _rgba((0.05, 0.05, 0.06))
    p.box(o, (0, 0, 0.01), (0.08, 0.1, 0.01), rgba=dark)
    p.box(o, (0, 0, 0.08), (0.015, 0.02, 0.07), rgba=dark)
    screen = (0.1, 0.2, 0.35) if rng.random() < 0.6 else (0.02, 0.02, 0.03)
    p.box(o, (0.01, 0, 0.12 + h), (0.02, w, h), rgba=dark)
    p.box(o, (0.032, 0, 0.12 + h), (0.002, w - 0.015, h - 0.015), rgba=_rgba(screen))


def bin_(scene, rng, x, y, z0=0.0) -> None:
    p = Placer(scene, x, y, 0.0, z0)
    r, h = rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.5)
    col = [(0.2, 0.3, 0.6), (0.2, 0.5, 0.2), (0.15, 0.15, 0.15), (0.6, 0.6, 0.6)][int(rng.integers(4))]
    p.part(CLASS_ID["object"], "cylinder", (r, h), (0, 0, h), rgba=_rgba(col))


_SKIN = [(0.95, 0.8, 0.68), (0.85, 0.65, 0.5), (0.65, 0.45, 0.32), (0.42, 0.28, 0.2), (0.3, 0.2, 0.15)]


def person(scene, rng, x, y, yaw, z0=0.0) -> None:
    """A standing figure: legs, torso, arms and head in capsules and a sphere."""
    p = Placer(scene, x, y, yaw, z0)
    c = CLASS_ID["person"]
    s = rng.uniform(0.9, 1.05)  # overall scale, 1.0 ≈ 1.78 m
    skin = _rgba(_SKIN[int(rng.integers(len(_SKIN)))])
    shirt = _rgba(tuple(rng.uniform(0.05, 0.9, 3)))
    pants = _rgba(tuple(rng.uniform(0.05, 0.4, 3)))
    leg_len = 0.82 * s
    for sy in (-1, 1):
        p.part(c, "capsule", (0.065 * s, leg_len / 2 - 0.06), (0, sy * 0.1 * s, leg_len / 2 + 0.02), rgba=pants)
        p.box(c, (0.04, sy * 0.1 * s, 0.03), (0.12 * s, 0.05 * s, 0.03), rgba=_rgba((0.1, 0.08, 0.06)))
    torso_h = 0.56 * s
    p.part(c, "ellipsoid", (0.13 * s, 0.21 * s, torso_h / 2), (0, 0, leg_len + torso_h / 2), rgba=shirt)
    swing = rng.uniform(-0.35, 0.35)
    for sy in (-1, 1):
        q = [math.cos(sy * swing / 2), 0.0, math.sin(sy * swing / 2), 0.0]
        p.part(c, "capsule", (0.05 * s, 0.27 * s), (0, sy * 0.27 * s, leg_len + torso_h - 0.3 * s), q, rgba=shirt)
    p.part(c, "capsule", (0.05 * s, 0.04 * s), (0, 0, leg_len + torso_h + 0.05 * s), rgba=skin)
    p.part(c, "sphere", (0.11 * s,), (0.01, 0, leg_len + torso_h + 0.17 * s), rgba=skin)
    if rng.random() < 0.6:
        hair = _rgba(tuple(rng.uniform(0.02, 0.35, 3)))
        p.part(c, "ellipsoid", (0.115 * s, 0.115 * s, 0.07 * s), (-0.015, 0, leg_len + torso_h + 0.22 * s), rgba=hair)


# --------------------------------------------------------------------------- outdoor props


def _cone_mesh(name: str, radius: float, height: float, n: int = 12) -> Mesh:
    import trimesh

    m = trimesh.creation.cone(radius=radius, height=height, sections=n)
    return Mesh(name, np.asarray(m.vertices), np.asarray(m.faces))


def tree(scene, rng, x, y, z0, leaf_mats, bark_mat, max_height=6.5) -> None:
    p = Placer(scene, x, y, rng.uniform(0, 2 * math.pi), z0)
    v = CLASS_ID["vegetation"]
    h = rng.uniform(3.0, max_height)
    leaf = leaf_mats[int(rng.integers(len(leaf_mats)))]
    if rng.random() < 0.35:  # conifer: stacked cones
        tr = 0.12
        p.part(v, "cylinder", (tr, h * 0.2), (0, 0, h * 0.2), material=bark_mat)
        r = h * rng.uniform(0.22, 0.3)
        name = f"cone_{len(scene.meshes)}"
        scene.meshes.append(_cone_mesh(name, r, h * 0.85))
        p.part(v, "mesh", (), (0, 0, h * 0.15), material=leaf, mesh=name)
    else:
        tr = rng.uniform(0.1, 0.2)
        trunk_h = h * rng.uniform(0.35, 0.5)
        p.part(v, "cylinder", (tr, trunk_h / 2), (0, 0, trunk_h / 2), material=bark_mat)
        cr = (h - trunk_h) * 0.55 + 0.3
        p.part(v, "ellipsoid", (cr, cr * rng.uniform(0.85, 1.1), (h - trunk_h) / 2 + 0.2), (0, 0, trunk_h + (h - trunk_h) / 2),
               material=leaf)
        for _ in range(int(rng.integers(1, 4))):
            a = rng.uniform(0, 2 * math.pi)
            rr = cr * rng.uniform(0.45, 0.7)
            p.part(v, "sphere", (rr,), (0.6 * cr * math.cos(a), 0.6 * cr * math.sin(a), trunk_h + rng.uniform(0.3, 0.7) * (h - trunk_h)),
                   material=leaf)


def bush(scene, rng, x, y, z0, leaf_mats) -> None:
    p = Placer(scene, x, y, rng.uniform(0, 2 * math.pi), z0)
    r = rng.uniform(0.35, 0.8)
    p.part(CLASS_ID["vegetation"], "ellipsoid", (r * rng.uniform(1.0, 1.6), r, r * rng.uniform(0.6, 0.9)), (0, 0, r * 0.5),
           material=leaf_mats[int(rng.integers(len(leaf_mats)))])


_CAR_COLOURS = [(0.7, 0.05, 0.05), (0.05, 0.15, 0.45), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1), (0.45, 0.47, 0.5),
                (0.1, 0.35, 0.2), (0.9, 0.75, 0.2)]


def car(scene, rng, x, y, yaw, z0=0.0) -> tuple[float, float]:
    """A car (or a van); returns its half length and half width."""
    p = Placer(scene, x, y, yaw, z0)
    c = CLASS_ID["vehicle"]
    van = rng.random() < 0.25
    L = rng.uniform(2.1, 2.5) if not van else rng.uniform(2.4, 2.8)
    W = rng.uniform(0.85, 0.95)
    body = _rgba(jitter_color(rng, _CAR_COLOURS[int(rng.integers(len(_CAR_COLOURS)))], 0.05))
    glass = _rgba((0.08, 0.1, 0.14))
    dark = _rgba((0.03, 0.03, 0.03))
    p.box(c, (0, 0, 0.55), (L, W, 0.3), rgba=body)
    if van:
        p.box(c, (-0.25, 0, 1.2), (L - 0.5, W - 0.02, 0.38), rgba=body)
        p.box(c, (L - 0.74, 0, 1.2), (0.01, W - 0.08, 0.3), rgba=glass)
    else:
        cl = L * 0.55
        p.box(c, (-0.15, 0, 1.08), (cl, W - 0.06, 0.24), rgba=body)
        p.box(c, (cl - 0.14, 0, 1.08), (0.015, W - 0.1, 0.19), rgba=glass)
        p.box(c, (-0.15, 0, 1.1), (cl - 0.15, W - 0.05, 0.16), rgba=glass)
    for sx in (-1, 1):
        for sy in (-1, 1):
            p.part(c, "cylinder", (0.33, 0.11), (sx * (L - 0.6), sy * (W - 0.05), 0.33), _ROLL90, rgba=dark)
    p.box(c, (L, 0, 0.55), (0.02, W - 0.1, 0.08), rgba=_rgba((0.9, 0.9, 0.8)))
    return L, W


def fence(scene, rng, x0, y0, x1, y1, mat, height=None, z_of=None) -> None:
    """A fence from (x0, y0) to (x1, y1): posts and two rails, or pickets."""
    f = CLASS_ID["fence"]
    length = math.hypot(x1 - x0, y1 - y0)
    yaw = math.atan2(y1 - y0, x1 - x0)
    h = height or rng.uniform(0.9, 1.4)
    z_of = z_of or (lambda x, y: 0.0)
    n = max(1, int(length / 2.0))
    picket = rng.random() < 0.5
    for k in range(n):
        a, b = k / n, (k + 1) / n
        xa, ya = x0 + a * (x1 - x0), y0 + a * (y1 - y0)
        xb, yb = x0 + b * (x1 - x0), y0 + b * (y1 - y0)
        seg = length / n
        p = Placer(scene, (xa + xb) / 2, (ya + yb) / 2, yaw, z_of((xa + xb) / 2, (ya + yb) / 2))
        p.box(f, (-seg / 2, 0, h / 2), (0.05, 0.05, h / 2), material=mat)
        for zr in (0.3 * h, 0.8 * h):
            p.box(f, (0, 0, zr), (seg / 2, 0.02, 0.04), material=mat)
        if picket:
            m = int(seg / 0.25)
            for j in range(1, m):
                p.box(f, (-seg / 2 + j * seg / m, 0.03, h * 0.45), (0.04, 0.01, h * 0.45), material=mat)
    p = Placer(scene, x1, y1, yaw, z_of(x1, y1))
    p.box(f, (0, 0, h / 2), (0.05, 0.05, h / 2), material=mat)


def bench(scene, rng, x, y, yaw, mat, z0=0.0, half_length=(0.7, 1.0)) -> None:
    p = Placer(scene, x, y, yaw, z0)
    f = CLASS_ID["furniture"]
    L = rng.uniform(*half_length)
    p.box(f, (0, 0, 0.45), (0.22, L, 0.03), material=mat)
    p.box(f, (-0.2, 0, 0.75), (0.03, L, 0.18), material=mat)
    for sy in (-1, 1):
        p.box(f, (0, sy * (L - 0.1), 0.22), (0.2, 0.03, 0.22), rgba=_rgba((0.15, 0.15, 0.15)))


def garden_table(scene, rng, x, y, mat, z0=0.0) -> None:
    p = Placer(scene, x, y, 0.0, z0)
    f = CLASS_ID["furniture"]
    r = rng.uniform(0.45, 0.7)
    p.part(f, "cylinder", (r, 0.025), (0, 0, 0.72), material=mat)
    p.part(f, "cylinder", (0.04, 0.35), (0, 0, 0.36), material=mat)
    p.part(f, "cylinder", (0.3, 0.02), (0, 0, 0.02), material=mat)
    for k in range(int(rng.integers(2, 5))):
        a = k * 2 * math.pi / 4 + rng.uniform(-0.3, 0.3)
        chair(scene, rng, x + (r + 0.35) * math.cos(a), y + (r + 0.35) * math.sin(a), a + math.pi,
              (0.85, 0.85, 0.82), (0.3, 0.3, 0.3), z0)


def lamp_post(scene, rng, x, y, z0=0.0) -> None:
    p = Placer(scene, x, y, 0.0, z0)
    o = CLASS_ID["other"]
    h = rng.uniform(3.5, 4.5)
    p.part(o, "cylinder", (0.16, 0.25), (0, 0, 0.25), rgba=_rgba((0.2, 0.22, 0.24)))  # base
    p.part(o, "cylinder", (0.09, h / 2), (0, 0, h / 2), rgba=_rgba((0.2, 0.22, 0.24)))
    p.part(o, "sphere", (0.2,), (0, 0, h + 0.1), rgba=_rgba((0.95, 0.95, 0.85)))


def street_sign(scene, rng, x, y, yaw, z0=0.0) -> None:
    """A post with a sign plate facing along local x (class other, like lamp posts)."""
    p = Placer(scene, x, y, yaw, z0)
    o = CLASS_ID["other"]
    h = rng.uniform(2.0, 2.5)
    p.part(o, "cylinder", (0.05, h / 2), (0, 0, h / 2), rgba=_rgba((0.6, 0.6, 0.62)))
    col = [(0.85, 0.1, 0.1), (0.1, 0.35, 0.75), (0.95, 0.8, 0.1), (0.1, 0.5, 0.2)][int(rng.integers(4))]
    p.box(o, (0.06, 0, h - 0.3), (0.02, rng.uniform(0.3, 0.45), rng.uniform(0.25, 0.4)), rgba=_rgba(col))


def parked_robot(scene, rng, x, y, yaw, z0=0.0) -> None:
    """A parked wheeled robot (a delivery robot outdoors, a lab UGV indoors; class other, like
    the two robots of the dataset)."""
    p = Placer(scene, x, y, yaw, z0)
    o = CLASS_ID["other"]
    s = rng.uniform(1.0, 1.5)
    body = _rgba(jitter_color(rng, [(0.9, 0.9, 0.88), (0.25, 0.25, 0.28), (0.85, 0.45, 0.1), (0.2, 0.3, 0.5)]
                              [int(rng.integers(4))], 0.05))
    dark = _rgba((0.05, 0.05, 0.05))
    p.box(o, (0, 0, 0.3 * s), (0.33 * s, 0.25 * s, 0.17 * s), rgba=body)
    p.box(o, (-0.03 * s, 0, 0.5 * s), (0.25 * s, 0.2 * s, 0.04 * s), rgba=dark)
    for sx in (-1, 1):
        for sy in (-1, 1):
            p.part(o, "cylinder", (0.1 * s, 0.035 * s), (sx * 0.22 * s, sy * 0.27 * s, 0.1 * s), _ROLL90, rgba=dark)
    if rng.random() < 0.6:  # a mast with a sensor head
        p.box(o, (0.2 * s, 0, 0.75 * s), (0.025, 0.025, 0.22 * s), rgba=dark)
        p.box(o, (0.22 * s, 0, 0.98 * s), (0.04, 0.09, 0.04), rgba=body)


def mailbox(scene, rng, x, y, yaw, z0=0.0) -> None:
    p = Placer(scene, x, y, yaw, z0)
    o = CLASS_ID["object"]
    p.box(o, (0, 0, 0.55), (0.04, 0.04, 0.55), rgba=_rgba((0.3, 0.2, 0.1)))
    p.box(o, (0, 0, 1.15), (0.25, 0.12, 0.12), rgba=_rgba(jitter_color(rng, (0.15, 0.2, 0.5), 0.2)))

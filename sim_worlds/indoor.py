"""The indoor world: one floor of a lab building (after CoPeD's NYUARPL).

A corridor runs along x with rooms on both sides; each room opens on the corridor through a
doorway (with an open door leaf) or a wide lab-bay opening, and holds benches with monitors,
chairs, shelves with boxes, crates, bins and people. Walls, floor, ceiling and light panels
close the space, so no pixel sees background.
"""

from __future__ import annotations

import math

import numpy as np

from sim_worlds import assets, textures
from sim_worlds.classes import CLASS_ID
from sim_worlds.scene import Light, Material, Scene, Texture

WALL_H = 3.0
WALL_T = 0.12
DOOR_H = 2.2

_WALL_COLOURS = [(0.92, 0.9, 0.85), (0.85, 0.87, 0.88), (0.78, 0.85, 0.8), (0.8, 0.84, 0.92), (0.9, 0.84, 0.74),
                 (0.95, 0.95, 0.95)]
_FLOOR_COLOURS = [(0.55, 0.55, 0.56), (0.62, 0.58, 0.5), (0.4, 0.45, 0.5), (0.7, 0.68, 0.62), (0.45, 0.5, 0.42)]
_DOOR_COLOURS = [(0.55, 0.38, 0.22), (0.35, 0.45, 0.6), (0.75, 0.75, 0.72), (0.6, 0.2, 0.15), (0.25, 0.3, 0.35)]


def _materials(scene: Scene, rng: np.random.Generator) -> dict:
    t = textures
    fc = textures.jitter_color(rng, _FLOOR_COLOURS[int(rng.integers(len(_FLOOR_COLOURS)))])
    if rng.random() < 0.6:
        floor_img = t.tiles(rng, fc, [x * 0.6 * 255 for x in fc], n=int(rng.integers(2, 5)))
    else:
        floor_img = t.mottled(rng, fc, 0.25)
    scene.textures += [
        Texture("floor", floor_img),
        Texture("wall", t.mottled(rng, (0.9, 0.9, 0.9), 0.06)),
        Texture("wood", t.wood(rng, textures.jitter_color(rng, (0.62, 0.45, 0.28)))),
        Texture("laminate", t.mottled(rng, textures.jitter_color(rng, (0.85, 0.85, 0.82)), 0.05)),
        Texture("cardboard", t.mottled(rng, (0.66, 0.5, 0.32), 0.2, 64)),
        Texture("door", t.wood(rng, (1.0, 1.0, 1.0))),
    ]
    walls = [textures.jitter_color(rng, _WALL_COLOURS[int(i)], 0.03) for i in rng.choice(len(_WALL_COLOURS), 3, False)]
    mats = {
        "floor": Material("floor", texture="floor", texrepeat=(1.0, 1.0), texuniform=True, specular=0.3, shininess=0.5),
        "ceiling": Material("ceiling", rgba=(0.93, 0.93, 0.92, 1), texture="wall", texuniform=True, texrepeat=(0.5, 0.5)),
        "walls": [Material(f"wall{i}", rgba=(*c, 1), texture="wall", texuniform=True, texrepeat=(0.5, 0.5)) for i, c in enumerate(walls)],
        "frame": Material("frame", rgba=(*textures.jitter_color(rng, (0.4, 0.4, 0.42)), 1), specular=0.4),
        "door": Material("door", rgba=(*textures.jitter_color(rng, _DOOR_COLOURS[int(rng.integers(len(_DOOR_COLOURS)))]), 1),
                         texture="door", texuniform=True, texrepeat=(1.5, 1.5)),
        "wood": Material("wood", texture="wood", texuniform=True, texrepeat=(1.2, 1.2)),
        "laminate": Material("laminate", texture="laminate", texuniform=True),
        "metal": Material("metal", rgba=(0.55, 0.57, 0.6, 1), specular=0.6, shininess=0.6),
        "shelf": Material("shelf", rgba=(*textures.jitter_color(rng, (0.3, 0.35, 0.45), 0.2), 1), specular=0.3),
        "boxes": [Material("cardboard", texture="cardboard", texuniform=True, texrepeat=(2, 2)),
                  Material("crate_blue", rgba=(0.15, 0.3, 0.65, 1)), Material("crate_grey", rgba=(0.35, 0.35, 0.38, 1)),
                  Material("crate_red", rgba=(0.7, 0.2, 0.15, 1))],
        "panel": Material("panel", rgba=(1, 1, 0.97, 1), emission=0.9),
    }
    for v in mats.values():
        scene.materials += v if isinstance(v, list) else [v]
    return mats


def _split(rng, lo: float, hi: float, wmin: float, wmax: float) -> list[tuple[float, float]]:
    """Cut [lo, hi] into pieces of width in [wmin, wmax] (the last absorbs the rest)."""
    cuts = [lo]
    while hi - cuts[-1] > wmax + wmin:
        cuts.append(cuts[-1] + rng.uniform(wmin, wmax))
    cuts.append(hi)
    return list(zip(cuts[:-1], cuts[1:]))


def _wall_x(scene, x0, x1, y, mat, openings=()):
    """A wall along x at y from x0 to x1 with doorway openings [(xa, xb, height)], lintels above."""
    w = CLASS_ID["wall"]
    xs = [x0]
    for xa, xb, _ in sorted(openings):
        xs += [xa, xb]
    xs.append(x1)
    for a, b in zip(xs[0::2], xs[1::2]):
        if b - a > 1e-3:
            scene.box(w, ((a + b) / 2, y, WALL_H / 2), ((b - a) / 2, WALL_T / 2, WALL_H / 2), material=mat)
    for xa, xb, h in openings:
        scene.box(w, ((xa + xb) / 2, y, (h + WALL_H) / 2), ((xb - xa) / 2, WALL_T / 2, (WALL_H - h) / 2), material=mat)


def _wall_y(scene, y0, y1, x, mat):
    scene.box(CLASS_ID["wall"], (x, (y0 + y1) / 2, WALL_H / 2), (WALL_T / 2, (y1 - y0) / 2, WALL_H / 2), material=mat)


class _Room:
    """Free-space bookkeeping for furnishing one rectangular room."""

    def __init__(self, x0, y0, x1, y1, keep_clear):
        self.x0, self.y0, self.x1, self.y1 = x0, y0, x1, y1
        self.taken = list(keep_clear)  # (xa, ya, xb, yb) rectangles

    def fits(self, r) -> bool:
        xa, ya, xb, yb = r
        if xa < self.x0 or xb > self.x1 or ya < self.y0 or yb > self.y1:
            return False
        return all(xb <= t[0] or xa >= t[2] or yb <= t[1] or ya >= t[3] for t in self.taken)

    def take(self, r) -> bool:
        if self.fits(r):
            self.taken.append(r)
            return True
        return False


def _furnish(scene, rng, room: _Room, back_y: float, facing: float, mats) -> None:
    """Benches along the back wall with chairs and monitors, shelves on the side walls, crates,
    bins and people in what is left."""
    into = -math.copysign(1.0, facing)  # direction from the back wall into the room along y
    x = room.x0 + 0.1
    while x < room.x1 - 1.3:
        L = rng.uniform(1.2, 2.2)
        d = rng.uniform(0.65, 0.8)
        if x + L > room.x1 - 0.1:
            break
        yb = back_y + into * (d / 2 + 0.02)
        rect = (x, min(yb - d / 2, yb + d / 2), x + L, max(yb - d / 2, yb + d / 2))
        if rng.random() < 0.8 and room.take(rect):
            h = rng.uniform(0.72, 0.9)
            top = mats["wood"].name if rng.random() < 0.5 else mats["laminate"].name
            assets.table(scene, rng, x + L / 2, yb, 0.0, L, d, h, top, (0.5, 0.52, 0.55))
            for k in range(int(rng.integers(0, 3))):
                mx = x + (k + 0.5) * L / 2.5 + rng.uniform(-0.1, 0.1)
                assets.monitor(scene, rng, mx, yb - into * 0.1, math.pi / 2 * into, h)
            if rng.random() < 0.5:
                assets.crate(scene, rng, x + L * rng.uniform(0.3, 0.8), yb, rng.uniform(-0.3, 0.3), _pick(rng, mats["boxes"]),
                             z0=h, stack=False)
            for k in range(int(rng.integers(1, 3))):
                cx = x + (k + 0.5) * L / 2 + rng.uniform(-0.1, 0.1)
                cy = yb + into * (d / 2 + 0.3)
                if room.take((cx - 0.3, cy - 0.3, cx + 0.3, cy + 0.3)):
                    assets.chair(scene, rng, cx, cy, -math.pi / 2 * into + rng.uniform(-0.5, 0.5),
                                 tuple(rng.uniform(0.05, 0.6, 3)), (0.15, 0.15, 0.15))
        x += L + rng.uniform(0.2, 0.6)
    for side, xw in ((1, room.x0), (-1, room.x1)):  # shelves against the side walls
        if rng.random() < 0.75:
            w, dd, h = rng.uniform(0.8, 1.3), rng.uniform(0.35, 0.45), rng.uniform(1.5, 1.9)
            for _ in range(4):
                cy = rng.uniform(min(room.y0, room.y1) + w / 2 + 0.1, max(room.y0, room.y1) - w / 2 - 0.1)
                cx = xw + side * (dd / 2 + 0.02)
                if room.take((cx - dd / 2, cy - w / 2, cx + dd / 2, cy + w / 2)):
                    assets.shelf(scene, rng, cx, cy, 0.0 if side > 0 else math.pi, w, dd, h, mats["shelf"].name, [m.name for m in mats["boxes"]])
                    break
    for _ in range(int(rng.integers(2, 6))):  # crates and bins on the floor
        for _ in range(10):
            cx, cy = rng.uniform(room.x0 + 0.3, room.x1 - 0.3), rng.uniform(room.y0 + 0.3, room.y1 - 0.3)
            if room.take((cx - 0.4, cy - 0.4, cx + 0.4, cy + 0.4)):
                if rng.random() < 0.75:
                    assets.crate(scene, rng, cx, cy, rng.uniform(0, math.pi), _pick(rng, mats["boxes"]))
                else:
                    assets.bin_(scene, rng, cx, cy)
                break
    for _ in range(int(rng.integers(1, 4))):  # people
        for _ in range(10):
            cx, cy = rng.uniform(room.x0 + 0.4, room.x1 - 0.4), rng.uniform(room.y0 + 0.4, room.y1 - 0.4)
            if room.take((cx - 0.35, cy - 0.35, cx + 0.35, cy + 0.35)):
                assets.person(scene, rng, cx, cy, rng.uniform(0, 2 * math.pi))
                break
    if rng.random() < 0.6:  # a parked lab robot (class other, like the dataset's own robots)
        for _ in range(10):
            cx, cy = rng.uniform(room.x0 + 0.6, room.x1 - 0.6), rng.uniform(room.y0 + 0.6, room.y1 - 0.6)
            if room.take((cx - 0.55, cy - 0.55, cx + 0.55, cy + 0.55)):
                assets.parked_robot(scene, rng, cx, cy, rng.uniform(0, 2 * math.pi))
                break


def _pick(rng, mats):
    return mats[int(rng.integers(len(mats)))].name


def build_indoor(rng: np.random.Generator) -> Scene:
    L, Wd = rng.uniform(16.0, 22.0), rng.uniform(10.5, 13.0)
    cw = rng.uniform(2.2, 2.8)
    xa, xb, ya, yb = -L / 2, L / 2, -Wd / 2, Wd / 2
    scene = Scene("indoor", bounds=(xa, ya, xb, yb), zfar=40.0)
    amb = rng.uniform(0.25, 0.4)
    scene.headlight = (amb, rng.uniform(0.25, 0.4))
    mats = _materials(scene, rng)
    wmats = [m.name for m in mats["walls"]]

    scene.box(CLASS_ID["floor"], (0, 0, -0.05), (L / 2 + 0.3, Wd / 2 + 0.3, 0.05), material="floor")
    scene.box(CLASS_ID["wall"], (0, 0, WALL_H + 0.05), (L / 2 + 0.3, Wd / 2 + 0.3, 0.05), material="ceiling")
    for sx, x in ((1, xa), (-1, xb)):
        _wall_y(scene, ya, yb, x - sx * WALL_T / 2, wmats[0])
    corridor_keep = []
    for side in (-1, 1):  # -1: rooms south of the corridor, +1: north
        y_in, y_out = side * cw / 2, side * Wd / 2
        openings = []
        rooms = _split(rng, xa, xb, 3.6, 6.0)
        _wall_x(scene, xa, xb, y_out + side * WALL_T / 2, wmats[0])  # exterior wall
        for i, (r0, r1) in enumerate(rooms):
            if i > 0:
                _wall_y(scene, min(y_in, y_out), max(y_in, y_out), r0, wmats[(i + side) % 3])
            wide = rng.random() < 0.25
            dw = rng.uniform(1.8, 2.4) if wide else rng.uniform(0.95, 1.1)
            dx = rng.uniform(r0 + 0.35, r1 - 0.35 - dw)
            openings.append((dx, dx + dw, DOOR_H))
            fm = mats["frame"].name
            for xe in (dx, dx + dw):  # door frame posts
                scene.box(CLASS_ID["wall"], (xe, y_in, DOOR_H / 2), (0.04, WALL_T / 2 + 0.02, DOOR_H / 2), material=fm)
            scene.box(CLASS_ID["wall"], (dx + dw / 2, y_in, DOOR_H + 0.04), (dw / 2 + 0.04, WALL_T / 2 + 0.02, 0.04), material=fm)
            if not wide:  # an open door leaf, hinged at one post, swung into the room
                hinge_left = rng.random() < 0.5
                hx = dx + 0.05 if hinge_left else dx + dw - 0.05
                open_a = rng.uniform(math.radians(65), math.radians(105))
                base = 0.0 if hinge_left else math.pi
                a = base + side * open_a * (1 if hinge_left else -1)
                lw = dw - 0.1
                cx, cy = hx + math.cos(a) * lw / 2, y_in + side * WALL_T / 2 + math.sin(a) * lw / 2
                scene.box(CLASS_ID["door"], (cx, cy, (DOOR_H - 0.02) / 2), (lw / 2, 0.025, (DOOR_H - 0.02) / 2), yaw=a,
                          material="door")
                scene.box(CLASS_ID["door"], (cx + math.cos(a) * lw * 0.38, cy + math.sin(a) * lw * 0.38, 1.0),
                          (0.06, 0.045, 0.015), yaw=a, material="metal")
            ry0, ry1 = sorted((y_in + side * WALL_T / 2, y_out))
            keep = [(dx - 0.3, min(y_in, y_in + side * 1.6), dx + dw + 0.3, max(y_in, y_in + side * 1.6))]
            cxm, cym = (r0 + r1) / 2, (ry0 + ry1) / 2
            keep.append((cxm - 0.7, cym - 0.7, cxm + 0.7, cym + 0.7))  # a free middle for the robot to turn in
            room = _Room(r0 + WALL_T / 2, ry0, r1 - WALL_T / 2, ry1, keep)
            _furnish(scene, rng, room, y_out, side, mats)
            scene.goals.append((cxm, cym))
            scene.goals.append((dx + dw / 2, side * 0.2))  # in front of the doorway, in the corridor
            corridor_keep.append((dx - 0.5, dx + dw + 0.5))
        _wall_x(scene, xa, xb, y_in, wmats[(side + 1) % 3], openings)
    # Corridor clutter: one or two parked robots, then people, crates and bins along the walls,
    # away from the doorways.
    n_robots = int(rng.integers(1, 3))
    for k in range(n_robots + int(rng.integers(3, 7))):
        for _ in range(20):
            x = rng.uniform(xa + 0.6, xb - 0.6)
            if all(not (a < x < b) for a, b in corridor_keep):
                corridor_keep.append((x - 0.5, x + 0.5))
                side = rng.choice([-1, 1])
                y = side * (cw / 2 - 0.3)
                kind = rng.random()
                if k < n_robots:
                    assets.parked_robot(scene, rng, x, side * (cw / 2 - 0.45), rng.choice([0.0, math.pi]) + rng.uniform(-0.3, 0.3))
                elif kind < 0.45:
                    assets.person(scene, rng, x, y * 0.6, rng.uniform(0, 2 * math.pi))
                elif kind < 0.75:
                    assets.crate(scene, rng, x, y, rng.uniform(0, math.pi), _pick(rng, mats["boxes"]))
                else:
                    assets.bin_(scene, rng, x, y)
                break
    scene.goals += [(xa + 1.0, 0.0), (xb - 1.0, 0.0)]
    # Light panels along the corridor and in the rooms; spot lights pointing down.
    for x in np.arange(xa + 2.0, xb - 1.0, rng.uniform(2.5, 3.5)):
        scene.box(CLASS_ID["wall"], (float(x), 0.0, WALL_H - 0.01), (0.3, 0.3, 0.01), material="panel")
    warm = rng.uniform(-0.08, 0.08)
    diffuse = rng.uniform(0.35, 0.55)
    for k in range(3):
        x = xa + (k + 0.5) * L / 3
        scene.lights.append(Light(pos=(float(x), float(rng.uniform(-2, 2)), WALL_H - 0.05), dir=(0, 0, -1),
                                  diffuse=(diffuse + warm, diffuse, diffuse - warm), attenuation=(1.0, 0.0, 0.0)))
    sd = rng.normal(size=3)
    sd[2] = -abs(sd[2]) - 1.0
    scene.lights.append(Light(pos=(0, 0, 10), dir=tuple(sd / np.linalg.norm(sd)), diffuse=(0.25, 0.25, 0.25), directional=True))
    return scene

"""The outdoor world: a street with houses (after CoPeD's HOUSEA).

Grass-covered terrain (a height field, flat around the houses, hills beyond), a road with a
dashed centre line and sidewalks, cars parked at the kerb, lamp posts, street signs, benches,
picnic sets, people and delivery robots; two or three houses with gable roofs, windows, doors and
chimneys, each with a paved path to its front door and a driveway (a car on most), fences, trees
and bushes, garden furniture, bins and mailboxes. Background pixels are sky.

The ground robot's tour (``Scene.route``) is a loop along the street: east along the road with
side trips up each path to the front door and up each driveway, back west along the south
sidewalk.
"""

from __future__ import annotations

import math

import numpy as np

from sim_worlds import assets, textures
from sim_worlds.classes import CLASS_ID
from sim_worlds.scene import HeightField, Light, Material, Mesh, Scene, Texture

HALF = 45.0  # terrain half size (m)
FLAT = 20.0  # flat square half size around the origin (m)
ROOF_TOP = 8.0  # no roof ridge is higher (m): the drone flies above

_SIDING = [(0.92, 0.9, 0.84), (0.75, 0.82, 0.88), (0.85, 0.78, 0.62), (0.62, 0.7, 0.62), (0.9, 0.9, 0.9), (0.7, 0.55, 0.45)]
_ROOF = [(0.35, 0.2, 0.15), (0.25, 0.25, 0.28), (0.45, 0.3, 0.25), (0.2, 0.25, 0.35)]
_DOOR = [(0.5, 0.15, 0.1), (0.15, 0.25, 0.45), (0.95, 0.95, 0.95), (0.2, 0.35, 0.25), (0.45, 0.3, 0.18)]


def _terrain(rng) -> np.ndarray:
    n = 96
    xs = np.linspace(-HALF, HALF, n)
    X, Y = np.meshgrid(xs, xs)  # rows = y, cols = x
    h = np.zeros_like(X)
    for _ in range(14):
        cx, cy = rng.uniform(-HALF, HALF, 2)
        r = rng.uniform(6, 16)
        h += rng.uniform(1.0, 4.0) * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * r * r))
    d = np.maximum(np.abs(X), np.abs(Y))
    ramp = np.clip((d - FLAT) / 8.0, 0, 1)
    return h * ramp**2


def _roof_mesh(name, L, W, rise, overhang) -> Mesh:
    """Gable roof over a L × W footprint (ridge along x), as a closed prism."""
    hx, hy = L / 2 + overhang, W / 2 + overhang
    v = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0], [-hx, 0, rise], [hx, 0, rise]], float)
    f = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [0, 4, 3], [1, 2, 5], [0, 3, 2], [0, 2, 1]])
    return Mesh(name, v, f)


def _house(scene, rng, x, y, yaw, mats) -> dict:
    """A house whose front (door side) faces local −y; returns its footprint and door position."""
    p = assets.Placer(scene, x, y, yaw)
    b = CLASS_ID["building"]
    L, W = rng.uniform(8.0, 12.0), rng.uniform(6.5, 9.0)
    floors = int(rng.integers(1, 3))
    H = 2.8 * floors + 0.3
    siding = mats["siding"][int(rng.integers(len(mats["siding"])))]
    p.box(b, (0, 0, H / 2), (L / 2, W / 2, H / 2), material=siding)
    p.box(b, (0, 0, 0.15), (L / 2 + 0.08, W / 2 + 0.08, 0.15), material="foundation")
    rise = min(rng.uniform(1.8, 3.0), ROOF_TOP - H)
    name = f"roof_{len(scene.meshes)}"
    scene.meshes.append(_roof_mesh(name, L, W, rise, 0.45))
    p.part(b, "mesh", (), (0, 0, H), material=mats["roof"][int(rng.integers(len(mats["roof"])))], mesh=name)
    if rng.random() < 0.7:
        p.box(b, (rng.uniform(-L / 3, L / 3), W / 5, H + rise * 0.7), (0.35, 0.35, rise * 0.6), material="brick")
    door_x = rng.uniform(-L / 4, L / 4)
    door_col = mats["door"]
    p.box(CLASS_ID["door"], (door_x, -W / 2 - 0.04, 1.1), (0.5, 0.05, 1.05), material=door_col)
    p.box(b, (door_x, -W / 2 - 0.25, 0.1), (0.9, 0.35, 0.1), material="foundation")  # step
    for fl in range(floors):
        z = 1.5 + 2.8 * fl
        for side, yy in ((-1, -W / 2 - 0.03), (1, W / 2 + 0.03)):
            for wx in np.arange(-L / 2 + 1.2, L / 2 - 0.8, rng.uniform(2.0, 2.8)):
                if fl == 0 and side < 0 and abs(wx - door_x) < 1.4:
                    continue
                p.box(b, (wx, yy, z), (0.55, 0.04, 0.65), material="window_frame")
                p.box(b, (wx, yy + side * 0.02, z), (0.47, 0.04, 0.57), material="glass")
        for xx in (-L / 2 - 0.03, L / 2 + 0.03):
            p.box(b, (xx, 0, z), (0.04, 0.55, 0.65), material="window_frame")
            p.box(b, (xx + np.sign(xx) * 0.02, 0, z), (0.04, 0.47, 0.57), material="glass")
    c, s = math.cos(yaw), math.sin(yaw)

    def world(lx, ly):
        return (x + c * lx - s * ly, y + s * lx + c * ly)

    return {"L": L, "W": W, "door": world(door_x, -W / 2 - 1.2), "world": world}


def _materials(scene, rng) -> dict:
    t = textures
    grass_rgb = t.jitter_color(rng, (0.32, 0.5, 0.2), 0.12)
    scene.textures += [
        Texture("grass", t.grass(rng, grass_rgb)),
        Texture("asphalt", t.asphalt(rng, t.jitter_color(rng, (0.3, 0.3, 0.32), 0.1), 128, line=(0.9, 0.85, 0.5))),
        Texture("paving", t.tiles(rng, t.jitter_color(rng, (0.68, 0.64, 0.58)), [130, 125, 115], n=4, variation=0.12)),
        Texture("siding", t.planks(rng, (1.0, 1.0, 1.0), rows=12)),
        Texture("brick", t.bricks(rng, t.jitter_color(rng, (0.6, 0.28, 0.2)), [190, 185, 175])),
        Texture("shingles", t.shingles(rng, (1.0, 1.0, 1.0))),
        Texture("leaves", t.mottled(rng, (0.8, 0.85, 0.7), 0.45, 64)),
        Texture("bark", t.wood(rng, (0.35, 0.25, 0.17), 64)),
        Texture("timber", t.wood(rng, (0.6, 0.5, 0.38), 64)),
    ]
    sidings = [t.jitter_color(rng, _SIDING[int(i)], 0.04) for i in rng.choice(len(_SIDING), 3, False)]
    roofs = [t.jitter_color(rng, _ROOF[int(i)], 0.05) for i in rng.choice(len(_ROOF), 2, False)]
    leaves = [t.jitter_color(rng, c, 0.1) for c in ((0.25, 0.45, 0.15), (0.18, 0.35, 0.12), (0.35, 0.5, 0.18))]
    fence_rgb = [(0.92, 0.92, 0.9), (0.45, 0.33, 0.22), (0.3, 0.3, 0.3)][int(rng.integers(3))]
    mats = [
        Material("grass", texture="grass", texrepeat=(0.25, 0.25), specular=0.0),
        Material("asphalt", texture="asphalt", texrepeat=(0.2, 0.2), specular=0.05),
        Material("paving", texture="paving", texrepeat=(0.5, 0.5)),
        Material("foundation", rgba=(0.55, 0.55, 0.53, 1)),
        Material("brick", texture="brick", texrepeat=(0.8, 0.8)),
        Material("window_frame", rgba=(0.95, 0.95, 0.95, 1)),
        Material("glass", rgba=(0.2, 0.28, 0.36, 1), specular=0.8, shininess=0.9),
        Material("bark", texture="bark", texrepeat=(2, 2)),
        Material("timber", texture="timber", texrepeat=(1.5, 1.5)),
        Material("fence", rgba=(*fence_rgb, 1), texture="timber", texrepeat=(1, 1)),
        Material("door_mat", rgba=(*t.jitter_color(rng, _DOOR[int(rng.integers(len(_DOOR)))], 0.05), 1)),
    ]
    mats += [Material(f"siding{i}", rgba=(*c, 1), texture="siding", texrepeat=(0.4, 0.4)) for i, c in enumerate(sidings)]
    mats += [Material(f"roof{i}", rgba=(*c, 1), texture="shingles", texrepeat=(0.5, 0.5)) for i, c in enumerate(roofs)]
    mats += [Material(f"leaves{i}", rgba=(*c, 1), texture="leaves", texrepeat=(0.7, 0.7), specular=0.0) for i, c in enumerate(leaves)]
    scene.materials += mats
    return {
        "siding": [f"siding{i}" for i in range(3)],
        "roof": [f"roof{i}" for i in range(2)],
        "leaves": [f"leaves{i}" for i in range(3)],
        "door": "door_mat",
    }


def _spread(rng, n: int, lo: float, hi: float, gap: float, taken=()) -> list[float]:
    """Up to ``n`` positions in [lo, hi] at least ``gap`` from each other and from ``taken``."""
    out: list[float] = []
    for _ in range(n * 20):
        if len(out) == n:
            break
        x = float(rng.uniform(lo, hi))
        if all(abs(x - t) >= gap for t in (*out, *taken)):
            out.append(x)
    return sorted(out)


def build_outdoor(rng: np.random.Generator) -> Scene:
    scene = Scene("outdoor", bounds=(-FLAT + 2, -FLAT + 0.5, FLAT - 2, FLAT - 2), zfar=120.0)
    scene.headlight = (rng.uniform(0.3, 0.45), rng.uniform(0.15, 0.3))
    sky_top = textures.jitter_color(rng, (0.35, 0.55, 0.85), 0.1)
    scene.sky = (sky_top, textures.jitter_color(rng, (0.85, 0.9, 0.95), 0.04))
    m = _materials(scene, rng)
    scene.heightfield = HeightField(_terrain(rng), HALF, HALF, "grass", CLASS_ID["terrain"])
    road = CLASS_ID["road"]

    # Road along x south of the houses; the terrain is flat under it across the whole square.
    ry = rng.uniform(-13.0, -10.0)
    rw = rng.uniform(2.6, 3.4)
    scene.box(road, (0, ry, 0.02), (FLAT + 6, rw, 0.02), material="asphalt")
    scene.box(road, (0, ry - rw - 0.9, 0.04), (FLAT + 6, 0.9, 0.04), material="paving")  # sidewalk across
    scene.box(road, (0, ry + rw + 0.9, 0.04), (FLAT + 6, 0.9, 0.04), material="paving")
    y0 = ry + rw + 1.8  # the north sidewalk's outer edge, where the front yards begin
    n_houses = int(rng.integers(2, 4))
    xs = [0.0] + [s * rng.uniform(15.0, 17.0) for s in ((-1, 1) if rng.random() < 0.5 else (1, -1))][: n_houses - 1]
    houses = []
    detours = []  # (x, [points]) side trips of the tour off the street: up a path to a door, up a driveway
    for i, hx in enumerate(xs):
        hy = rng.uniform(2.0, 4.0) if i == 0 else rng.uniform(3.0, 6.0)
        h = _house(scene, rng, hx + rng.uniform(-1, 1), hy, rng.uniform(-0.08, 0.08), {**m, "door": m["door"]})
        houses.append(h)
        dx, dy = h["door"]
        # paved path from the sidewalk to the door
        scene.box(road, (dx, (y0 + dy + 1.0) / 2, 0.03), (0.6, (dy + 1.0 - y0) / 2, 0.03), material="paving")
        detours.append((dx, [(dx, y0 - 0.4), (dx, y0 + 0.8), (dx, dy), (dx, y0 + 0.8), (dx, y0 - 0.4)]))
        # driveway beside the house, with a car on it
        side = 1 if rng.random() < 0.5 else -1
        gx = hx + side * (h["L"] / 2 + 2.2)
        scene.box(road, (gx, (y0 + hy) / 2, 0.025), (1.5, (hy - y0) / 2 + 1.0, 0.025), material="asphalt")
        top = hy - 1.0
        if rng.random() < 0.85:
            cy = (y0 + hy) / 2 + rng.uniform(-1, 1)
            half_len, _ = assets.car(scene, rng, gx, cy, math.pi / 2 + rng.uniform(-0.08, 0.08), 0.05)
            top = cy - half_len - 1.1
        if top > y0 + 0.5:
            detours.append((gx, [(gx, y0 - 0.4), (gx, top), (gx, y0 - 0.4)]))
        # front yard fence with a gap at the path
        if rng.random() < 0.8:
            fy = y0 + 0.5
            xl, xr = hx - h["L"] / 2 - 0.5, hx + h["L"] / 2 + 0.5
            assets.fence(scene, rng, xl, fy, dx - 0.9, fy, "fence")
            assets.fence(scene, rng, dx + 0.9, fy, min(xr, gx - 1.8) if side > 0 else xr, fy, "fence")
        # bushes along the front wall
        for bx in np.linspace(hx - h["L"] / 2 + 0.8, hx + h["L"] / 2 - 0.8, int(rng.integers(2, 5))):
            if abs(bx - dx) > 1.3:
                assets.bush(scene, rng, bx, hy - h["W"] / 2 - 0.8, 0.0, m["leaves"])
        scene.goals += [(dx, dy), (dx, y0 + 0.9)]
    # back-yard fence and garden furniture behind the main house
    h0 = houses[0]
    by = 2.0 + h0["W"] / 2 + rng.uniform(4.0, 7.0)
    assets.fence(scene, rng, -9.0, by + 2.5, 9.0, by + 2.5, "fence")
    assets.garden_table(scene, rng, rng.uniform(-3, 3), by - 0.5, "timber")
    assets.bench(scene, rng, rng.uniform(4, 6), by, -math.pi / 2, "timber")
    scene.goals += [(-6.0, by - 1.0), (6.5, by - 2.0), (-h0["L"] / 2 - 2.5, 2.0), (h0["L"] / 2 + 2.5, 1.0)]
    # a garden table in a front yard, seen from the street
    fx, fw = houses[-1]["world"](0, 0)[0], houses[-1]["L"] / 2
    assets.garden_table(scene, rng, fx + rng.choice([-1, 1]) * rng.uniform(1.5, fw), y0 + rng.uniform(2.2, 3.0), "timber")
    # the street: cars parked at the south kerb, benches, lamp posts and signs on the sidewalks,
    # people walking, delivery robots
    kerb = _spread(rng, int(rng.integers(2, 5)), -16.0, 16.0, 6.5)
    for cx in kerb:
        assets.car(scene, rng, cx, ry - rw + 1.05, float(rng.choice([0.0, math.pi])), 0.04)
    south = ry - rw - 0.9  # south sidewalk centre
    lamps = list(np.arange(rng.uniform(-18.0, -12.0), 18.0, rng.uniform(7.0, 9.0)))
    for lx in lamps:
        assets.lamp_post(scene, rng, float(lx), south - 0.6, 0.08)
    detour_xs = [d[0] for d in detours]
    for lx in _spread(rng, int(rng.integers(2, 4)), -17.0, 17.0, 6.0, detour_xs):
        assets.lamp_post(scene, rng, lx, ry + rw + 0.3, 0.08)
    for bx in _spread(rng, int(rng.integers(1, 3)), -15.0, 15.0, 5.0, lamps):
        assets.bench(scene, rng, bx, south - 0.5, math.pi / 2, "timber", 0.08, (1.0, 1.4))
    for bx in _spread(rng, int(rng.integers(2, 4)), -15.0, 15.0, 4.0, detour_xs):
        assets.bench(scene, rng, bx, y0 - 0.45, -math.pi / 2, "timber", 0.08, (1.0, 1.4))
    # picnic spots on the grass strip south of the street
    for tx in _spread(rng, int(rng.integers(3, 5)), -15.0, 15.0, 6.0):
        assets.garden_table(scene, rng, tx, south - 2.1, "timber")
        assets.bench(scene, rng, tx + rng.choice([-1, 1]) * 2.4, south - 2.0, math.pi / 2, "timber", 0.0, (0.9, 1.2))
    for sx in _spread(rng, int(rng.integers(2, 4)), -17.0, 17.0, 3.0, detour_xs):
        assets.street_sign(scene, rng, sx, ry + rw + 0.25, float(rng.choice([0.0, math.pi])), 0.08)
    n_people = int(rng.integers(5, 9))
    for k in range(n_people):  # on both sidewalks, crossing the road, in the yards
        px = rng.uniform(-15, 15)
        py = [south + rng.uniform(-0.4, 0.4), ry + rw + rng.uniform(0.5, 1.4), ry + rng.uniform(-rw, rw) * 0.5,
              y0 + rng.uniform(1.0, 2.5), south + rng.uniform(-0.4, 0.4), ry + rw + rng.uniform(0.5, 1.4),
              by - 2.0, ry + rng.uniform(-rw, rw) * 0.5][k % 8]
        assets.person(scene, rng, px, py, rng.uniform(0, 2 * math.pi), scene.ground_height(px, py))
    for _ in range(int(rng.integers(1, 3))):
        assets.parked_robot(scene, rng, rng.uniform(-15, 15), float(rng.choice([south, ry + rw + 0.9])),
                            float(rng.choice([0.0, math.pi])), 0.08)
    for h in houses:
        bx, by_ = h["door"]
        assets.bin_(scene, rng, bx + 1.8, ry + rw + 1.2, 0.08)
        assets.mailbox(scene, rng, bx - 1.4, ry + rw + 1.4, 0.0, 0.08)
    # clutter where the robot goes: bins, crates and boxes beside the places it visits (to the
    # side, so that a path to a door stays open)
    for gx, gy in list(scene.goals):
        a = rng.choice([0.0, math.pi]) + rng.uniform(-0.4, 0.4)
        ox, oy = gx + 1.6 * math.cos(a), gy + 1.6 * math.sin(a)
        if rng.random() < 0.5:
            assets.bin_(scene, rng, ox, oy, 0.0)
        else:
            assets.crate(scene, rng, ox, oy, rng.uniform(0, math.pi), "timber")
    # The tour: east along the north lane with the side trips up paths and driveways, back west
    # along the south sidewalk (a closed loop; each sequence starts at a random point of it).
    north = ry + rw * 0.45
    route = [(-16.5, north)]
    for x, pts in sorted(detours):
        route += [(x, north)] + pts + [(x, north)]
    route += [(16.5, north), (16.5, south)]
    route += [(float(x), south) for x in np.linspace(16.5, -16.5, 6)[1:]]
    scene.route = route
    # trees: some near the houses, more in the outskirts
    for _ in range(int(rng.integers(14, 24))):
        for _ in range(20):
            tx, ty = rng.uniform(-HALF + 5, HALF - 5, 2)
            if abs(ty - ry) < rw + 4 or any(abs(tx - hx) < 7.5 and -3 < ty < 12 for hx in xs):
                continue
            assets.tree(scene, rng, tx, ty, scene.heightfield.height_at(tx, ty) - 0.1, m["leaves"], "bark")
            break
    sun_el, sun_az = rng.uniform(0.5, 1.2), rng.uniform(0, 2 * math.pi)
    sun = (-math.cos(sun_el) * math.cos(sun_az), -math.cos(sun_el) * math.sin(sun_az), -math.sin(sun_el))
    warm = rng.uniform(0.0, 0.1)
    i = rng.uniform(0.55, 0.75)
    scene.lights.append(Light(pos=(0, 0, 50), dir=sun, diffuse=(i + warm, i, i - warm), directional=True,
                              specular=(0.2, 0.2, 0.2)))
    return scene

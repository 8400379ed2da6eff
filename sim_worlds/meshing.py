"""Triangle meshes of scene parts, merged so that a world renders in a few draw calls.

MuJoCo's classic renderer issues one draw call per geom, and on a software rasteriser the
per-geom cost dominates (a 670-geom lab floor: 41 ms per camera; the same parts merged into a few
dozen meshes: a few ms). So :func:`merge_parts` bakes all static parts that share a class and a
material into one mesh in world coordinates, with flat normals on boxes, smooth normals on curved
shapes, and texture coordinates in metres (``Material.texrepeat`` = repeats per metre). Parts with
a plain colour share one palette texture: every vertex of such a part samples its colour's cell.
"""

from __future__ import annotations

import numpy as np

from sim_worlds.scene import Mesh, Part, quat_to_mat

_BOX_FACES = [  # (normal axis, sign, u axis, v axis)
    (0, 1, 1, 2), (0, -1, 1, 2), (1, 1, 0, 2), (1, -1, 0, 2), (2, 1, 0, 1), (2, -1, 0, 1),
]


def _box(size):
    s = np.asarray(size, float)
    V, N, UV, F = [], [], [], []
    for axis, sign, ua, va in _BOX_FACES:
        corners = []
        for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            p = np.zeros(3)
            p[axis] = sign * s[axis]
            p[ua] = du * s[ua]
            p[va] = dv * s[va]
            corners.append(p)
        base = len(V)
        n = np.zeros(3)
        n[axis] = sign
        for p in corners:
            V.append(p)
            N.append(n)
            UV.append((p[ua], p[va]))
        F += [(base, base + 1, base + 2), (base, base + 2, base + 3)]  # oriented by _fix_winding
    return np.array(V), np.array(N), np.array(UV), np.array(F)


def _fix_winding(V, N, F):
    """Orient every triangle so that its geometric normal agrees with its vertices' normals."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    gn = np.cross(b - a, c - a)
    flip = np.einsum("ij,ij->i", gn, N[F[:, 0]] + N[F[:, 1]] + N[F[:, 2]]) < 0
    F = F.copy()
    F[flip] = F[flip][:, [0, 2, 1]]
    return F


def _cylinder(r, h, n=16):
    ang = np.linspace(0, 2 * np.pi, n + 1)
    ca, sa = np.cos(ang), np.sin(ang)
    V, N, UV, F = [], [], [], []
    for z in (-h, h):  # side rings
        for c, s_, a in zip(ca, sa, ang):
            V.append((r * c, r * s_, z))
            N.append((c, s_, 0.0))
            UV.append((a * r, z))
    for i in range(n):
        a0, a1, b0, b1 = i, i + 1, n + 1 + i, n + 2 + i
        F += [(a0, a1, b1), (a0, b1, b0)]
    for z, nz in ((-h, -1.0), (h, 1.0)):  # caps
        centre = len(V)
        V.append((0, 0, z))
        N.append((0, 0, nz))
        UV.append((0, 0))
        for c, s_ in zip(ca[:-1], sa[:-1]):
            V.append((r * c, r * s_, z))
            N.append((0, 0, nz))
            UV.append((r * c, r * s_))
        for i in range(n):
            F.append((centre, centre + 1 + i, centre + 1 + (i + 1) % n))
    return np.array(V, float), np.array(N, float), np.array(UV, float), np.array(F)


def _ellipsoid(radii, rows=8, cols=12):
    th = np.linspace(0, np.pi, rows + 1)
    ph = np.linspace(0, 2 * np.pi, cols + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    unit = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    r = np.asarray(radii, float)
    V = unit * r
    N = unit / r
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    UV = np.stack([P.ravel() * r[:2].mean(), T.ravel() * r[2]], 1)
    F = []
    for i in range(rows):
        for j in range(cols):
            a, b = i * (cols + 1) + j, (i + 1) * (cols + 1) + j
            F += [(a, b, b + 1), (a, b + 1, a + 1)]
    return V, N, UV, np.array(F)


def _capsule(r, h, rows=8, cols=12):
    V, N, UV, F = _ellipsoid((r, r, r), rows, cols)
    V = V.copy()
    V[:, 2] += np.where(V[:, 2] >= 0, h, -h)  # stretch the sphere's halves apart
    UV = UV.copy()
    UV[:, 1] = V[:, 2]
    return V, N, UV, F


def _mesh(mesh: Mesh):
    """Flat-shaded: every face gets its own three vertices carrying the face normal."""
    V0 = np.asarray(mesh.vertices, float)
    F0 = np.asarray(mesh.faces, int)
    V = V0[F0.ravel()]
    a, b, c = V0[F0[:, 0]], V0[F0[:, 1]], V0[F0[:, 2]]
    n = np.cross(b - a, c - a)
    centroid = V0.mean(0)
    n *= np.where(np.einsum("ij,ij->i", n, (a + b + c) / 3 - centroid) < 0, -1.0, 1.0)[:, None]  # outwards
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    N = np.repeat(n, 3, axis=0)
    # planar texture coordinates along the face's two dominant axes
    axis = np.abs(N).argmax(1)
    UV = np.where(axis[:, None] == 2, V[:, :2], np.where(axis[:, None] == 1, V[:, [0, 2]], V[:, [1, 2]]))
    return V, N, UV, np.arange(len(V)).reshape(-1, 3)


def part_triangles(part: Part, meshes: dict[str, Mesh]):
    """(vertices, normals, uv, faces) of ``part`` in world coordinates; uv in metres."""
    s = part.size
    if part.type == "box":
        V, N, UV, F = _box(s)
    elif part.type == "cylinder":
        V, N, UV, F = _cylinder(s[0], s[1])
    elif part.type == "sphere":
        V, N, UV, F = _ellipsoid((s[0], s[0], s[0]))
    elif part.type == "ellipsoid":
        V, N, UV, F = _ellipsoid(s)
    elif part.type == "capsule":
        V, N, UV, F = _capsule(s[0], s[1])
    elif part.type == "mesh":
        V, N, UV, F = _mesh(meshes[part.mesh])
    else:
        raise ValueError(f"cannot mesh part type {part.type!r}")
    F = _fix_winding(V, N, F)
    R = quat_to_mat(list(part.quat))
    return V @ R.T + np.asarray(part.pos, float), N @ R.T, UV, F


class Palette:
    """Flat colours as cells of one texture, so that differently coloured parts share a mesh."""

    CELL = 4

    def __init__(self):
        self.colours: list[tuple] = []
        self._index: dict[tuple, int] = {}

    def cell(self, rgb) -> int:
        key = tuple(int(round(255 * float(np.clip(c, 0, 1)))) for c in rgb[:3])
        if key not in self._index:
            self._index[key] = len(self.colours)
            self.colours.append(key)
        return self._index[key]

    @property
    def cols(self) -> int:
        return max(8, int(np.ceil(np.sqrt(max(1, len(self.colours))))))

    def uv(self, cell: int) -> tuple[float, float]:
        n = self.cols
        r, c = divmod(cell, n)
        return ((c + 0.5) / n, (r + 0.5) / n)

    def image(self) -> np.ndarray:
        n, k = self.cols, self.CELL
        img = np.zeros((n * k, n * k, 3), np.uint8)
        for i, col in enumerate(self.colours):
            r, c = divmod(i, n)
            img[r * k : (r + 1) * k, c * k : (c + 1) * k] = col
        return img


def merge_parts(parts: list[Part], meshes: dict[str, Mesh], repeat_of: dict[str, tuple], palette: Palette):
    """Group parts by (class, material) into merged meshes.

    Returns a list of ``(cls, material name or None for the palette, V, N, UV, F)``.
    """
    groups: dict[tuple, list] = {}
    for p in parts:
        key = (p.cls, p.material)
        groups.setdefault(key, []).append(p)
    out = []
    for (cls, material), members in groups.items():
        Vs, Ns, UVs, Fs = [], [], [], []
        offset = 0
        for p in members:
            V, N, UV, F = part_triangles(p, meshes)
            if material is None:
                UV = np.tile(palette.uv(palette.cell(p.rgba or (0.5, 0.5, 0.5))), (len(V), 1))
            else:
                UV = UV * np.asarray(repeat_of.get(material, (1.0, 1.0)), float)
            Vs.append(V)
            Ns.append(N)
            UVs.append(UV)
            Fs.append(F + offset)
            offset += len(V)
        out.append((cls, material, np.concatenate(Vs), np.concatenate(Ns), np.concatenate(UVs), np.concatenate(Fs)))
    return out

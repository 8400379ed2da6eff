"""Collision-free ground-robot tours on an occupancy grid (A* with a clearance cost).

The grid marks every footprint that blocks the robot (``Scene.footprints``), inflated by the
robot's radius; A* prefers cells far from obstacles; the result is shortcut, smoothed and
re-checked against the inflated grid, then resampled at constant spacing.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from sim_worlds.scene import Scene

RES = 0.1  # grid cell (m)


class Occupancy:
    def __init__(self, scene: Scene, robot_radius: float):
        import cv2

        x0, y0, x1, y1 = scene.bounds
        self.x0, self.y0 = x0, y0
        self.w, self.h = int(math.ceil((x1 - x0) / RES)), int(math.ceil((y1 - y0) / RES))
        occ = np.zeros((self.h, self.w), np.uint8)
        for pts in scene.footprints():
            cells = np.round((pts - [x0, y0]) / RES).astype(np.int32)
            hull = cv2.convexHull(cells)
            cv2.fillConvexPoly(occ, hull, 1)
        occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = 1
        self.clearance = cv2.distanceTransform((1 - occ).astype(np.uint8), cv2.DIST_L2, 5) * RES  # metres to nearest obstacle
        self.radius = robot_radius
        free = (self.clearance > robot_radius).astype(np.uint8)
        # keep the largest connected free region: a room whose doorway is blocked is not toured
        n, comp = cv2.connectedComponents(free, connectivity=8)
        if n > 1:
            sizes = np.bincount(comp.ravel())
            sizes[0] = 0
            free = comp == int(np.argmax(sizes))
        self.free = free.astype(bool)

    def cell(self, x, y):
        return int(round((y - self.y0) / RES)), int(round((x - self.x0) / RES))

    def point(self, r, c):
        return (self.x0 + c * RES, self.y0 + r * RES)

    def is_free(self, x, y) -> bool:
        r, c = self.cell(x, y)
        return 0 <= r < self.h and 0 <= c < self.w and bool(self.free[r, c])

    def nearest_free(self, x, y):
        """The free cell closest to (x, y), or None when there is none."""
        rr, cc = np.nonzero(self.free)
        if len(rr) == 0:
            return None
        r, c = self.cell(x, y)
        k = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
        return self.point(rr[k], cc[k])

    def segment_free(self, a, b) -> bool:
        n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / (RES / 2)))
        return all(self.is_free(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t) for t in np.linspace(0, 1, n))

    def astar(self, start, goal, comfort: float = 0.8):
        """Cell path from start to goal (world points), cheaper far from obstacles; None if none."""
        s, g = self.cell(*start), self.cell(*goal)
        if not (self.free[s] and self.free[g]):
            return None
        penalty = 4.0 * np.clip(comfort - self.clearance, 0, None) / comfort
        steps = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
                 (-1, -1, 1.414), (-1, 1, 1.414), (1, -1, 1.414), (1, 1, 1.414)]
        best = {s: 0.0}
        came = {}
        heap = [(0.0, s)]
        while heap:
            _, cur = heapq.heappop(heap)
            if cur == g:
                path = [cur]
                while cur in came:
                    cur = came[cur]
                    path.append(cur)
                return [self.point(r, c) for r, c in reversed(path)]
            cost = best[cur]
            r, c = cur
            for dr, dc, w in steps:
                nr, nc = r + dr, c + dc
                if 0 <= nr < self.h and 0 <= nc < self.w and self.free[nr, nc]:
                    nxt = (nr, nc)
                    ncost = cost + w * (1.0 + penalty[nr, nc])
                    if ncost < best.get(nxt, math.inf):
                        best[nxt] = ncost
                        came[nxt] = cur
                        heapq.heappush(heap, (ncost + math.hypot(nr - g[0], nc - g[1]), nxt))
        return None


def _shortcut(occ: Occupancy, pts: list) -> list:
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        j = min(len(pts) - 1, i + 40)
        while j > i + 1 and not occ.segment_free(pts[i], pts[j]):
            j -= 1
        out.append(pts[j])
        i = j
    return out


def _smooth(occ: Occupancy, pts: np.ndarray, rounds: int = 3) -> np.ndarray:
    """Chaikin corner cutting; keeps the unsmoothed corner wherever a cut leaves free space."""
    for _ in range(rounds):
        new = [pts[0]]
        for a, b in zip(pts[:-1], pts[1:]):
            q, r = 0.75 * a + 0.25 * b, 0.25 * a + 0.75 * b
            new += [q, r]
        new.append(pts[-1])
        cand = np.array(new)
        if all(occ.segment_free(p, q) for p, q in zip(cand[:-1], cand[1:])):
            pts = cand
        else:
            break
    return pts


def resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(2, int(s[-1] / spacing) + 1)
    t = np.linspace(0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], 1)


def _leg(occ: Occupancy, a, b, spacing: float) -> np.ndarray | None:
    cells = occ.astar(a, b)
    if cells is None:
        return None
    return resample(_smooth(occ, np.array(_shortcut(occ, cells))), spacing)


def plan_route(scene: Scene, occ: Occupancy, rng: np.random.Generator, length: float, spacing: float) -> np.ndarray:
    """A path of at least ``length`` metres along ``scene.route`` (a closed loop), from a random
    waypoint in a random direction; waypoints that cannot be reached are skipped."""
    pts = []
    for p in scene.route:
        q = p if occ.is_free(*p) else occ.nearest_free(*p)
        if q is not None and (not pts or math.hypot(q[0] - pts[-1][0], q[1] - pts[-1][1]) > 0.3):
            pts.append(q)
    if len(pts) < 2:
        raise RuntimeError(f"{scene.world} world has fewer than two reachable route points")
    if rng.random() < 0.5:
        pts = pts[::-1]
    k = int(rng.integers(len(pts)))
    cur = pts[k]
    pieces = [np.array([cur])]
    total, misses = 0.0, 0
    while total < length and misses < len(pts):
        k = (k + 1) % len(pts)
        seg = _leg(occ, cur, pts[k], spacing)
        if seg is None or len(seg) < 2:
            misses += 1
            continue
        misses = 0
        total += float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum())
        pieces.append(seg[1:])
        cur = pts[k]
    if total < length:
        raise RuntimeError(f"could not plan a {length:.0f} m tour along the {scene.world} world's route")
    return resample(np.concatenate(pieces), spacing)


def plan_tour(scene: Scene, rng: np.random.Generator, length: float, robot_radius: float = 0.4,
              spacing: float = 0.05) -> np.ndarray:
    """A collision-free path of at least ``length`` metres, sampled every ``spacing`` metres,
    shape (N, 2): along the scene's ``route`` when it has one, else visiting its goals in random
    order."""
    occ = Occupancy(scene, robot_radius)
    if scene.route:
        return plan_route(scene, occ, rng, length, spacing)
    goals = [g for g in (occ.nearest_free(*g) for g in scene.goals) if g is not None]
    if len(goals) < 2:
        raise RuntimeError(f"{scene.world} world has fewer than two reachable goals")
    # random order from a random goal (short sequences of one world start in different places)
    order = [int(i) for i in rng.permutation(len(goals))]
    cur = goals[order[0]]
    pieces = [np.array([cur])]
    total = 0.0
    k = 1
    tries = 0
    while total < length and tries < 200:
        tries += 1
        goal = goals[order[k % len(order)]]
        k += 1
        if math.hypot(goal[0] - cur[0], goal[1] - cur[1]) < 1.0:
            continue
        cells = occ.astar(cur, goal)
        if cells is None:
            continue
        pts = _smooth(occ, np.array(_shortcut(occ, cells)))
        seg = resample(pts, spacing)
        total += float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum())
        pieces.append(seg[1:])
        cur = goal
        if k % len(order) == 0:
            order = list(rng.permutation(len(goals)))
    path = np.concatenate(pieces)
    if total < length:
        raise RuntimeError(f"could not plan a {length:.0f} m tour in the {scene.world} world")
    return resample(path, spacing)

"""Procedural textures (numpy buffers), so that looks vary per seed without any asset files."""

from __future__ import annotations

import numpy as np


def value_noise(rng: np.random.Generator, size: int, octaves: tuple = (4, 8, 16, 32)) -> np.ndarray:
    """Smooth tileable-ish noise in [0, 1], (size, size) float32: a sum of upsampled random grids."""
    import cv2

    out = np.zeros((size, size), np.float32)
    total = 0.0
    for i, cells in enumerate(octaves):
        grid = rng.random((cells, cells)).astype(np.float32)
        grid = np.pad(grid, 1, mode="wrap")
        up = cv2.resize(grid, (size + 2 * size // cells, size + 2 * size // cells), interpolation=cv2.INTER_CUBIC)
        o = size // cells
        w = 0.5**i
        out += w * up[o : o + size, o : o + size]
        total += w
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _tint(n: np.ndarray, base, amp: float) -> np.ndarray:
    base = np.asarray(base, np.float32)
    img = base[None, None, :] * (1.0 + amp * (n[..., None] - 0.5) * 2.0)
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def jitter_color(rng: np.random.Generator, rgb, amount: float = 0.08) -> tuple:
    c = np.clip(np.asarray(rgb, float) * (1 + rng.uniform(-amount, amount)) + rng.uniform(-amount, amount, 3) * 0.5, 0, 1)
    return tuple(float(x) for x in c)


def mottled(rng, base, amp=0.25, size=128) -> np.ndarray:
    """Concrete, plaster, grass, foliage: tinted value noise."""
    return _tint(value_noise(rng, size), base, amp)


def grass(rng, base, size=256) -> np.ndarray:
    n = 0.6 * value_noise(rng, size, (4, 8, 16)) + 0.4 * rng.random((size, size)).astype(np.float32)
    img = _tint(n, base, 0.35).astype(np.float32)
    patches = value_noise(rng, size, (3, 6))[..., None]
    dry = np.array([0.62, 0.55, 0.3], np.float32) * 255
    img = img * (1 - 0.35 * patches) + dry * 0.35 * patches
    return np.clip(img, 0, 255).astype(np.uint8)


def tiles(rng, base, grout, n=4, size=128, variation=0.08) -> np.ndarray:
    """Square floor tiles with per-tile shade and grout lines."""
    cell = size // n
    size = cell * n
    shade = 1 + rng.uniform(-variation, variation, (n, n)).astype(np.float32)
    shade = np.kron(shade, np.ones((cell, cell), np.float32))
    n_img = value_noise(rng, size, (8, 16, 32))
    img = np.asarray(base, np.float32)[None, None] * shade[..., None] * (0.92 + 0.16 * n_img[..., None])
    idx = np.arange(size)
    line = (idx % cell) < max(1, size // 96)
    img[line, :, :] = grout
    img[:, line, :] = grout
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def wood(rng, base, size=128) -> np.ndarray:
    y = np.linspace(0, 1, size, dtype=np.float32)[:, None]
    n = value_noise(rng, size, (2, 4, 8))
    rings = 0.5 + 0.5 * np.sin((y * rng.uniform(18, 30) + 3 * n) * 2 * np.pi)
    return _tint(0.7 * rings + 0.3 * n, base, 0.22)


def planks(rng, base, size=128, rows=8) -> np.ndarray:
    """Horizontal siding or wooden boards: rows with their own shade and a dark seam."""
    img = wood(rng, base, size).astype(np.float32)
    h = size // rows
    for r in range(rows):
        img[r * h : (r + 1) * h] *= 1 + rng.uniform(-0.08, 0.08)
        img[r * h : r * h + max(1, h // 8)] *= 0.6
    return np.clip(img, 0, 255).astype(np.uint8)


def bricks(rng, base, mortar, size=128, rows=8, cols=4) -> np.ndarray:
    img = np.zeros((size, size, 3), np.float32)
    h, w = size // rows, size // cols
    n = value_noise(rng, size, (8, 16, 32))
    for r in range(rows):
        off = (w // 2) * (r % 2)
        for c in range(-1, cols + 1):
            x0 = c * w + off
            shade = np.asarray(base, np.float32) * (1 + rng.uniform(-0.12, 0.12))
            img[r * h : (r + 1) * h, max(0, x0) : max(0, min(size, x0 + w))] = shade
    img *= (0.9 + 0.2 * n)[..., None]
    idx = np.arange(size)
    img[(idx % h) < 2] = mortar
    for r in range(rows):
        off = (w // 2) * (r % 2)
        for c in range(cols + 1):
            x = (c * w + off) % size
            img[r * h : (r + 1) * h, x : x + 2] = mortar
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def shingles(rng, base, size=128, rows=10) -> np.ndarray:
    img = mottled(rng, base, 0.2, size).astype(np.float32)
    h = size // rows
    for r in range(rows):
        img[r * h : r * h + max(1, h // 5)] *= 0.55
        img[r * h : (r + 1) * h] *= 1 + rng.uniform(-0.1, 0.1)
    return np.clip(img, 0, 255).astype(np.uint8)


def asphalt(rng, base, size=128, line=None) -> np.ndarray:
    """Road surface; ``line`` = rgb of a dashed centre line running along the texture's x axis."""
    n = 0.5 * value_noise(rng, size, (8, 16)) + 0.5 * rng.random((size, size)).astype(np.float32)
    img = _tint(n, base, 0.25)
    if line is not None:
        c = size // 2
        w = max(1, size // 40)
        seg = (np.arange(size) % (size // 2)) < size // 4
        img[c - w : c + w, seg] = np.asarray(line, np.float32) * 255
    return img


def fabric(rng, base, size=64) -> np.ndarray:
    n = value_noise(rng, size, (16, 32))
    weave = ((np.arange(size)[:, None] + np.arange(size)[None, :]) % 4 < 2).astype(np.float32)
    return _tint(0.6 * n + 0.4 * weave, base, 0.15)

"""The ground robot's depth noise has the same statistics at every image size: the share of valid
noisy depth among in-range pixels of one view rendered at 96² is within 4 points of 224²."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

from sim_worlds.noise import DepthNoise, NoiseConfig  # noqa: E402


def corridor_view(size: int, fovy_deg: float = 55.0, height: float = 0.4) -> np.ndarray:
    """Planar depth (m) of a camera ``height`` above a floor, looking along a corridor 2.4 m wide
    with an end wall at 9 m and a 0.6 m box 2.5 m ahead, written out from the pinhole model
    (f = (S/2)/tan(fovy/2), principal point (S−1)/2): every pixel's ray hits the nearest surface."""
    f = (size / 2) / np.tan(np.radians(fovy_deg) / 2)
    c = (size - 1) / 2
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    x, y = (u - c) / f, (v - c) / f  # ray direction (x right, y down, z = 1 forward)
    z = np.full((size, size), 9.0)  # end wall
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = np.where(y > 0, height / y, np.inf)  # y·z = height
        ceiling = np.where(y < 0, (2.6 - height) / -y, np.inf)
        walls = np.where(x != 0, 1.2 / np.abs(x), np.inf)  # |x|·z = 1.2
        box_z = np.where((np.abs(x * 2.5) < 0.3) & (y * 2.5 > height - 0.6) & (y * 2.5 < height), 2.5, np.inf)
    for s in (floor, ceiling, walls, box_z):
        z = np.minimum(z, s)
    return z.astype(np.float32)


def _valid_share(model: DepthNoise, z: np.ndarray, draws: int) -> float:
    m = (z >= model.min_range) & (z <= model.max_range)
    return float(np.mean([(model.apply(z, np.random.default_rng(k))[m] > 0).mean() for k in range(draws)]))


def test_valid_share_on_a_written_out_corridor_does_not_depend_on_size():
    _, model = NoiseConfig().effective()
    share = {s: _valid_share(model, corridor_view(s), 12) for s in (64, 96, 224)}
    assert 0.8 < share[224] < 0.97, share  # the noise does drop depth: edges, holes, dropouts
    assert abs(share[96] - share[224]) <= 0.04, share
    assert abs(share[64] - share[224]) <= 0.04, share


def test_valid_share_of_a_rendered_view_does_not_depend_on_size():
    """The same frames of one indoor world at 96² and 224² (the layout and tour do not depend on
    the image size)."""
    from sim_worlds.noise_stats import valid_shares

    share = valid_shares("indoor", [96, 224], sequences=1, frames=4, seed=5, fps=1.0)
    assert 0.8 < share[224] < 0.98, share
    assert abs(share[96] - share[224]) <= 0.04, share


def test_edge_weight_band_has_the_same_width_in_angle():
    """A depth step across the image: the band's area (sum of the pixel shares) spans the same
    fraction of the image width at every size, 6 px of 224 (3 px either side of the step)."""
    model = DepthNoise()
    for size in (64, 96, 150, 224):
        z = np.full((size, size), 2.0, np.float32)
        z[:, size // 2:] = 3.0
        width = model.edge_weight(z).sum(axis=1).mean()
        assert abs(width / size - 6 / 224) < 1e-6, (size, width)

"""Sensor noise of the ground robot's RGB-D camera (REFERENCE §4).

Defaults (severity 1) are deliberately significant, as on a RealSense on a moving UGV, so that
the drone's clean, elevated view carries information the ground view lacks:

RGB: per-channel gain and brightness jitter, defocus + motion blur, then Gaussian read noise
plus signal-dependent shot noise, σ² = read_sigma² + shot_gain·I (I in 0–255).
Depth: axial Gaussian noise σ(z) = sigma0 + sigma_z2·z² (4.2 cm at 2 m by default), invalid
pixels at depth discontinuities, outside [min_range, max_range], in random blob holes and as
scattered dropouts; then millimetre quantisation (done by the writer's depth_to_mm).

``severity`` scales every noise amount (0 = clean images, ranges still applied; 2 = twice as
strong); ranges are sensor properties and do not scale.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

_REF_SIZE = 224.0  # pixel amounts below are for 224² images and scale with the image size


@dataclass
class RGBNoise:
    read_sigma: float = 5.0  # DN
    shot_gain: float = 0.3  # DN per DN of signal
    defocus_sigma: float = 0.7  # px
    motion_blur: float = 4.0  # px, maximum motion-blur length (uniform in [0, max])
    gain_jitter: float = 0.08  # std of per-channel gain
    brightness_jitter: float = 10.0  # DN, std of a brightness offset per frame

    def apply(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        img = rgb.astype(np.float32)
        scale = rgb.shape[0] / _REF_SIZE
        k = _blur_kernel(self.defocus_sigma * scale, rng.uniform(0, self.motion_blur * scale), rng.uniform(0, math.pi))
        if k is not None:
            img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)
        gain = 1.0 + self.gain_jitter * rng.standard_normal(3).astype(np.float32)
        img = img * gain + np.float32(self.brightness_jitter * rng.standard_normal())
        sigma = np.sqrt(np.float32(self.read_sigma**2) + np.float32(self.shot_gain) * np.clip(img, 0, None))
        img += sigma * rng.standard_normal(img.shape, dtype=np.float32)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _blur_kernel(sigma: float, length: float, angle: float) -> np.ndarray | None:
    if sigma < 0.05 and length < 1.0:
        return None
    r = int(math.ceil(max(3 * sigma, length / 2))) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    n = max(1, int(round(length * 2)))
    for t in np.linspace(-length / 2, length / 2, n):
        k[int(round(r + t * math.sin(angle))), int(round(r + t * math.cos(angle)))] += 1
    if sigma >= 0.05:
        import cv2

        k = cv2.GaussianBlur(k, (2 * r + 1, 2 * r + 1), sigma)
    return k / k.sum()


@dataclass
class DepthNoise:
    sigma0: float = 0.002  # m
    sigma_z2: float = 0.01  # 1/m: σ(z) = sigma0 + sigma_z2·z²
    min_range: float = 0.3  # m
    max_range: float = 8.0  # m
    edge_jump: float = 0.05  # relative depth step between neighbours that counts as an edge
    edge_drop: float = 0.7  # probability that a pixel in the edge band is invalid
    edge_width: float = 1.5  # px, width of the band either side of an edge
    holes: float = 3.0  # mean number of blob holes per frame
    hole_radius: float = 0.035  # of the image size, mean blob radius
    dropout: float = 0.01  # scattered invalid pixels

    def sigma(self, z):
        """Configured axial σ (m) at depth ``z`` (m)."""
        return self.sigma0 + self.sigma_z2 * np.square(z)

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy float32 depth in metres, 0 = invalid, from clean planar depth (0 = nothing hit)."""
        import cv2

        z = depth.astype(np.float32)
        valid = z > 0
        h, w = z.shape
        scale = h / _REF_SIZE
        # depth discontinuities: relative jump to a 4-neighbour
        zpad = np.pad(z, 1, mode="edge")
        jump = np.zeros_like(z)
        for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            jump = np.maximum(jump, np.abs(zpad[dy : dy + h, dx : dx + w] - z))
        edge = ((jump > self.edge_jump * np.maximum(z, 1e-3)) | ~valid).astype(np.uint8)
        width = int(round(self.edge_width * scale))
        if width > 0:
            edge = cv2.dilate(edge, np.ones((2 * width + 1, 2 * width + 1), np.uint8))
        drop = (edge > 0) & (rng.random(z.shape, dtype=np.float32) < self.edge_drop)
        drop |= rng.random(z.shape, dtype=np.float32) < self.dropout
        holes = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.poisson(self.holes))):
            cx, cy = rng.uniform(0, w), rng.uniform(0, h)
            rx, ry = (self.hole_radius * h * rng.uniform(0.5, 1.6) for _ in range(2))
            cv2.ellipse(holes, (int(cx), int(cy)), (max(1, int(rx)), max(1, int(ry))), rng.uniform(0, 180), 0, 360, 1, -1)
        drop |= holes > 0
        noisy = z + self.sigma(z).astype(np.float32) * rng.standard_normal(z.shape, dtype=np.float32)
        keep = valid & ~drop & (z >= self.min_range) & (z <= self.max_range) & (noisy > 0)
        return np.where(keep, noisy, np.float32(0.0))


@dataclass
class NoiseConfig:
    """Ground-robot sensor noise; ``severity`` scales every amount (see module doc)."""

    severity: float = 1.0
    rgb: RGBNoise = field(default_factory=RGBNoise)
    depth: DepthNoise = field(default_factory=DepthNoise)

    def effective(self) -> tuple[RGBNoise, DepthNoise]:
        s = float(self.severity)
        r = self.rgb
        d = self.depth
        rgb = replace(r, read_sigma=r.read_sigma * s, shot_gain=r.shot_gain * s, defocus_sigma=r.defocus_sigma * s,
                      motion_blur=r.motion_blur * s, gain_jitter=r.gain_jitter * s, brightness_jitter=r.brightness_jitter * s)
        depth = replace(d, sigma0=d.sigma0 * s, sigma_z2=d.sigma_z2 * s, edge_drop=min(1.0, d.edge_drop * s),
                        holes=d.holes * s, dropout=min(1.0, d.dropout * s))
        return rgb, depth

    def as_dict(self) -> dict:
        rgb, depth = self.effective()
        return {
            "severity": self.severity,
            "model": "rgb: gain/brightness jitter, defocus+motion blur, gaussian read + shot noise "
            "(var = read_sigma^2 + shot_gain*I); depth: sigma(z) = sigma0 + sigma_z2*z^2 axial gaussian, "
            "edge/range/hole/dropout invalidation, mm quantisation",
            "rgb": asdict(rgb),
            "depth": asdict(depth),
            "configured": {"rgb": asdict(self.rgb), "depth": asdict(self.depth)},
            "agents": ["ground"],
        }

    @classmethod
    def from_dict(cls, obj: dict | None) -> NoiseConfig:
        """From ``{"severity": s, "rgb": {...}, "depth": {...}}`` (any part may be left out)."""
        obj = dict(obj or {})
        unknown = set(obj) - {"severity", "rgb", "depth"}
        if unknown:
            raise ValueError(f"unknown noise settings {sorted(unknown)}; known: severity, rgb, depth")
        return cls(severity=float(obj.get("severity", 1.0)), rgb=RGBNoise(**obj.get("rgb", {})),
                   depth=DepthNoise(**obj.get("depth", {})))

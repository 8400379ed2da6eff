"""sim_worlds: procedural MuJoCo worlds (indoor lab floor, outdoor house) with a noisy ground
robot and a following drone, written as caml-seg datasets. Torch-free.

Importing this package selects headless EGL rendering (unless the environment already chose).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from sim_worlds.classes import CLASSES, WORLD_CLASSES, class_table  # noqa: E402
from sim_worlds.noise import DepthNoise, NoiseConfig, RGBNoise  # noqa: E402
from sim_worlds.pipeline import GENERATOR_VERSION, WORLDS, generate  # noqa: E402

__all__ = ["CLASSES", "GENERATOR_VERSION", "WORLD_CLASSES", "WORLDS", "DepthNoise", "NoiseConfig", "RGBNoise", "class_table", "generate"]

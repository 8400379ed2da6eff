"""Write a PNG of registered frames (register_aerial=ground_plane), one strip per frame: ground RGB |
drone RGB | the drone's RGB warped into the ground camera | its label warped | the ground label.

    python scripts/registration_figure.py --out docs/registration.png \
        DATASET:SEQUENCE:FRAME [DATASET:SEQUENCE:FRAME ...] [--size 96]

docs/registration.png is the experiment's indoor and outdoor training worlds (generator v3 names):
    python scripts/registration_figure.py --out docs/registration.png \
        datasets/exp-indoor-f15x20-fps1-n1-s96-seed0-g3:seq_003:5 \
        datasets/exp-outdoor-f15x20-fps1-n1-s96-seed0-g3:seq_002:8
Each strip's numbers (printed): the share of the ground robot's labelled pixels that are
registered, and the share of those with both labels on which the two agree.
"""

from __future__ import annotations

import argparse

import numpy as np

from caml_seg.viz.registration import registration_strip
from caml_seg.viz.strips import BACKGROUND, write_png


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("frames", nargs="+", metavar="DATASET:SEQUENCE:FRAME")
    p.add_argument("--size", type=int, default=96, help="the training size the views are registered at (default 96)")
    p.add_argument("--tile", type=int, default=160, help="tile height in the PNG (default 160)")
    p.add_argument("--out", required=True, help="PNG to write")
    args = p.parse_args(argv)
    strips = []
    for spec in args.frames:
        root, seq, index = spec.rsplit(":", 2)
        img, numbers = registration_strip(root, seq, int(index), args.size, args.tile)
        print(spec, {k: round(v, 3) for k, v in numbers.items()})
        strips.append(img)
    width = max(s.shape[1] for s in strips)
    rows = [np.pad(s, ((0, 6), (0, width - s.shape[1]), (0, 0)), constant_values=BACKGROUND[0]) for s in strips]
    write_png(args.out, np.concatenate(rows, axis=0))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

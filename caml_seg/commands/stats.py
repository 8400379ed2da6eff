"""caml-seg stats DATASET: how often each class is seen, per robot (share of frames, share of pixels)."""

from __future__ import annotations

import argparse

DESCRIPTION = """\
Count, for every robot of a caml-seg dataset, the share of its labelled frames that contain each
class and the class's share of its labelled pixels (ignore = 255 left out). Classes the world
declares (dataset.json meta.world_classes) that the ego robot sees in fewer than --min-frames of
its frames or less than --min-pixels of its pixels are marked (low); --check makes that exit 1.

The same table straight from the simulator, without writing a dataset:
  python -m sim_worlds.class_stats --world outdoor --sequences 8 --frames 20 --size 96
"""


def register(sub) -> argparse.ArgumentParser:
    # the options are sim_worlds.class_stats's (not imported here: it loads MuJoCo, and --help stays fast)
    p = sub.add_parser("stats", help="class frequencies per robot: share of frames with each class, share of pixels",
                       description=DESCRIPTION, epilog="example:\n  caml-seg stats datasets/outdoor-s0 --markdown",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", metavar="DATASET", help="a caml-seg dataset folder (the one holding dataset.json)")
    p.add_argument("--markdown", action="store_true", help="print a markdown table")
    p.add_argument("--check", action="store_true",
                   help="exit 1 when a class the world declares is seen too rarely by the ego robot")
    p.add_argument("--min-frames", type=float, default=0.10,
                   help="least share of ego frames containing each declared class (default: %(default)s)")
    p.add_argument("--min-pixels", type=float, default=0.003,
                   help="least share of ego labelled pixels of each declared class (default: %(default)s)")
    return p


def run(args: argparse.Namespace) -> int:
    from sim_worlds.class_stats import dataset_stats, report

    return report(dataset_stats(args.dataset), args)

"""caml-seg experiment: reproduce the paper's comparison on the synthetic worlds, over seeds."""

from __future__ import annotations

import argparse

EPILOG = """\
Trains FCN, AML, CAML, Pre-fusion CAML and a two-robot RGB student without distillation on a
synthetic indoor and outdoor world for each seed, evaluates each (plus the CAML teacher, and the
CAML and Pre-fusion students on the ground robot alone), and writes a results table in the
paper's form, per-class tables and plots. Interrupted runs resume when the command is rerun.
key=value overrides apply to every training run (e.g. epochs=8 size=64).

examples:
  caml-seg experiment --seeds 0,1,2                                 # CPU-sized, a few hours on 2 cores
  caml-seg experiment --seeds 0,1,2 --preset paper --gen-size 224 --frames 400   # GPU
"""


def register(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("experiment", help="train and compare every variant on both synthetic worlds over seeds",
                       description="Reproduce the paper's comparison on the synthetic worlds.", epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", metavar="W[,W]", default="indoor,outdoor", help="comma-separated (default: indoor,outdoor)")
    p.add_argument("--seeds", metavar="K[,K]", default="0,1,2", help="training seeds, comma-separated (default: 0,1,2)")
    p.add_argument("--frames", type=int, metavar="N", default=60, help="frames per generated sequence (default: 60)")
    p.add_argument("--sequences", type=int, metavar="M", default=5, help="sequences per world (default: 5; the last validates)")
    p.add_argument("--gen-size", type=int, metavar="S", default=128, help="rendered image side (default: 128)")
    p.add_argument("--data-seed", type=int, metavar="K", default=0, help="seed of the generated worlds (default: 0)")
    p.add_argument("--test-sequences", type=int, metavar="M", default=6,
                   help="sequences of held-out test worlds (data seed + 1000) every row is also evaluated on; "
                        "the headline table uses them (0 = validation only; default: %(default)s)")
    p.add_argument("--preset", choices=["default", "paper"], default="default", help="training preset: default (CPU-sized) or paper (224², 200 epochs; GPU)")
    p.add_argument("--out", metavar="DIR", default="runs/experiment", help="folder for all runs (default: runs/experiment)")
    p.add_argument("--results", metavar="FILE", default="docs/results.md", help="markdown report (default: docs/results.md)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="training config overrides for every run")
    return p


def run(args: argparse.Namespace) -> int:
    from caml_seg.experiment import main_cli

    return main_cli(args)

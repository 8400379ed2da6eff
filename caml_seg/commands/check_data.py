"""caml-seg check-data DIR: validate a dataset folder and list every problem with its file."""

from __future__ import annotations

import argparse
import sys


def register(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "check-data",
        help="validate a dataset folder (dataset.json, frames.jsonl, every PNG)",
        description=(
            "Validate a caml-seg dataset against the format (datasets/README.md): missing or "
            "unreadable files, truncated PNGs, wrong sizes, channels or dtypes (depth must be "
            "uint16 millimetres), label ids outside the class table, non-finite poses or "
            "intrinsics, frames.jsonl lines that do not parse, sequences listed but absent. "
            "Prints every problem with its file. Exit 0 when clean, 2 otherwise."
        ),
    )
    p.add_argument("dir", metavar="DIR", help="dataset folder (the one holding dataset.json)")
    p.add_argument("--quiet", action="store_true", help="print only problems, no progress or summary")
    return p


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from caml_seg.data.check import CheckSummary, check_dataset

    summary = CheckSummary()
    with tqdm(desc="checking frames", unit="frame", disable=args.quiet or None, file=sys.stderr) as bar:
        problems = check_dataset(args.dir, summary, progress=bar.update)
    for p in problems:
        print(p)
    if not args.quiet:
        status = "clean" if not problems else f"{len(problems)} problem(s)"
        print(
            f"{args.dir}: {status} — {summary.sequences} sequence(s), {summary.frames} frame(s), "
            f"{summary.images} image(s), {summary.labeled} labelled ego frame(s)",
            file=sys.stderr,
        )
    return 2 if problems else 0

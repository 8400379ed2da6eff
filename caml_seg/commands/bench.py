"""caml-seg bench: parameters, FLOPs, latency, communication package and training throughput."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "bench",
        help="measure every variant's deployed student: params, FLOPs, latency, bytes sent, training speed",
        description=(
            "Benchmark the deployed student of each variant in one run on one device: parameters, "
            "FLOPs, latency per frame and per batch of 32, the ground robot's own compute against "
            "the drone's, the serialised feature-map package one robot sends the other per frame "
            "(float32 and float16), and training frames/s on in-memory tensors. Prints a markdown "
            "table; see caml_seg/bench.py for exactly what each column measures."
        ),
    )
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON (DESIGN.md §5 schema)")
    p.add_argument("--markdown", metavar="FILE",
                   help="also write the markdown table to FILE (e.g. docs/benchmarks.md)")
    p.add_argument("--size", type=int, default=224, help="square input side in pixels (default: 224, the paper's)")
    p.add_argument("--variants", default="fcn,aml,caml,prefusion", help="comma-separated (default: all four)")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto (cuda when available; default)")
    p.add_argument("--repeats", type=int, default=9, help="timed repetitions per latency figure (median)")
    p.add_argument("--train-batch", type=int, help="batch for the throughput figure (default: 8 on CPU, 32 on CUDA)")
    return p


def run(args: argparse.Namespace) -> int:
    import json

    from caml_seg.errors import UsageError

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    from caml_seg.bench import markdown_table, run_bench
    from caml_seg.models import VARIANTS

    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise UsageError(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    if args.size < 32 or args.repeats < 1:
        raise UsageError("--size must be at least 32 and --repeats at least 1")
    if args.device not in ("auto", "cpu") and not args.device.startswith("cuda"):
        raise UsageError(f"--device must be cpu, cuda or auto, got {args.device!r}")
    result = run_bench(variants, size=args.size, device=args.device, repeats=args.repeats,
                       train_batch=args.train_batch,
                       progress=lambda v: print(f"benchmarking {v} ...", file=sys.stderr, flush=True))
    table = markdown_table(result)
    print(table)
    from caml_seg.data.format import write_bytes_atomic

    if args.json:
        write_bytes_atomic(Path(args.json), (json.dumps(result, indent=1) + "\n").encode())
    if args.markdown:
        cmd = "caml-seg bench " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["bench"] else "caml-seg bench"
        text = f"# Benchmarks\n\nCommand: `{cmd}`\n\n{table}"
        write_bytes_atomic(Path(args.markdown), text.encode())
    return 0

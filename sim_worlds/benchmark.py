"""Throughput of aligned two-robot frames: end to end (render RGB + depth + labels for both
robots, noise, PNG encode, write) against the rendering ceiling of the same scenes (render only).

    python -m sim_worlds.benchmark --size 224 --frames 150 --workers 2

Each worker process runs one sequence (its own world layout) with one rasteriser thread; the
figure is total frames over wall time, scene construction excluded.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def _run(args):
    world, size, frames, index, render_only = args
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from sim_worlds.pipeline import Settings, sequence_fps

    s = Settings(world=world, frames=frames, size=size, seed=0, sequences=index + 1)
    return sequence_fps(s, index, frames, render_only)


def measure(world: str, size: int, frames: int, workers: int, render_only: bool) -> float:
    """Aligned frames per second over ``workers`` processes."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        results = pool.map(_run, [(world, size, frames, i, render_only) for i in range(workers)])
    # processes run side by side: throughput = sum of each one's frames / its own time
    return sum(n / t for n, t in results)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=224, help="square image side (default: %(default)s)")
    p.add_argument("--frames", type=int, default=150, help="frames per worker (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="processes (default: %(default)s)")
    p.add_argument("--worlds", default="indoor,outdoor", help="comma-separated (default: %(default)s)")
    p.add_argument("--json", default=None, help="also write the results to this file")
    a = p.parse_args(argv)
    rows = []
    for world in a.worlds.split(","):
        ceiling = measure(world, a.size, a.frames, a.workers, render_only=True)
        e2e = measure(world, a.size, a.frames, a.workers, render_only=False)
        rows.append({"world": world, "size": a.size, "workers": a.workers, "end_to_end_fps": round(e2e, 1),
                     "render_only_fps": round(ceiling, 1), "ratio": round(e2e / ceiling, 3)})
        r = rows[-1]
        print(f"{world:8s} {a.size}²  end-to-end {r['end_to_end_fps']:6.1f} frames/s   render-only {r['render_only_fps']:6.1f}"
              f" frames/s   ratio {100 * r['ratio']:.0f}%  ({a.workers} workers, {a.frames} frames each)", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "cpus": os.cpu_count(), "time": time.strftime("%Y-%m-%d %H:%M")}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

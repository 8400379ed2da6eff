"""Throughput of aligned two-robot frames: end to end (render RGB + depth + labels for both
robots, noise, PNG encode, write) against the rendering ceiling of the same scenes (render only).

    python -m sim_worlds.benchmark --size 224 --frames 120 --workers 2

Each worker process runs one sequence (its own world layout) with one rasteriser thread; the
figure is total frames over wall time, scene construction excluded. The two measurements
alternate ``--rounds`` times in the same worker processes (a barrier keeps the workers in the
same phase), and each figure is the median over the rounds; the ratio is the median of the
rounds' own ratios, so that a load change on a shared machine between a ceiling and its
end-to-end run moves it less. CPU milliseconds per frame (per process, all its threads) and
their ratio are printed too: they depend much less than frames per second on what else the
machine runs (with nothing else running, both ratios come close; under load the CPU one is the
steadier).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

_SYNC = None


def _init(sync, threads: int):
    global _SYNC
    _SYNC = sync
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    import cv2

    cv2.setNumThreads(threads)  # as generate's workers do


def _run(args):
    world, size, frames, index, rounds = args
    from sim_worlds.pipeline import Settings, sequence_timings

    s = Settings(world=world, frames=frames, size=size, seed=0, sequences=index + 1)
    return sequence_timings(s, index, frames, rounds, _SYNC)


def measure(world: str, size: int, frames: int, workers: int, rounds: int = 3) -> dict:
    """Ceiling and end-to-end aligned frames per second over ``workers`` processes."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    sync = ctx.Barrier(workers)
    with ctx.Pool(workers, initializer=_init, initargs=(sync, 1)) as pool:
        results = pool.map(_run, [(world, size, frames, i, rounds) for i in range(workers)])
    per_round = {}
    for res in results:
        for ph in res:
            d = per_round.setdefault((ph["round"], ph["mode"]), {"fps": 0.0, "cpu_ms": []})
            d["fps"] += ph["frames"] / ph["wall_s"]  # processes run side by side: sum of their rates
            d["cpu_ms"].append(1000 * ph["cpu_s"] / ph["frames"])
    rows = []
    for r in range(rounds):
        c, e = per_round[(r, "render")], per_round[(r, "full")]
        rows.append({"render_only_fps": c["fps"], "end_to_end_fps": e["fps"], "ratio": e["fps"] / c["fps"],
                     "render_only_cpu_ms": statistics.mean(c["cpu_ms"]), "end_to_end_cpu_ms": statistics.mean(e["cpu_ms"])})
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {"world": world, "size": size, "workers": workers, "frames": frames, "rounds": rows,
            "end_to_end_fps": round(med["end_to_end_fps"], 1), "render_only_fps": round(med["render_only_fps"], 1),
            "ratio": round(med["ratio"], 3), "render_only_cpu_ms": round(med["render_only_cpu_ms"], 2),
            "end_to_end_cpu_ms": round(med["end_to_end_cpu_ms"], 2),
            "cpu_ratio": round(med["render_only_cpu_ms"] / med["end_to_end_cpu_ms"], 3)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=224, help="square image side (default: %(default)s)")
    p.add_argument("--frames", type=int, default=120, help="frames per worker and round (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="processes (default: %(default)s)")
    p.add_argument("--rounds", type=int, default=3, help="alternating ceiling/end-to-end rounds (default: %(default)s)")
    p.add_argument("--worlds", default="indoor,outdoor", help="comma-separated (default: %(default)s)")
    p.add_argument("--json", default=None, help="also write the results to this file")
    a = p.parse_args(argv)
    rows = []
    for world in a.worlds.split(","):
        r = measure(world, a.size, a.frames, a.workers, a.rounds)
        rows.append(r)
        rounds = " ".join(f"{100 * x['ratio']:.0f}%" for x in r["rounds"])
        print(f"{world:8s} {a.size}²  end-to-end {r['end_to_end_fps']:6.1f} frames/s   render-only {r['render_only_fps']:6.1f}"
              f" frames/s   ratio {100 * r['ratio']:.0f}% (rounds {rounds})   CPU/frame {r['end_to_end_cpu_ms']:.1f} vs"
              f" {r['render_only_cpu_ms']:.1f} ms = {100 * r['cpu_ratio']:.0f}%  ({a.workers} workers, {a.frames} frames"
              f" each, median of {a.rounds})",
              flush=True)
    if a.json:
        from pathlib import Path

        from caml_seg.data.format import write_json_atomic

        write_json_atomic(Path(a.json), {"rows": rows, "cpus": os.cpu_count(), "load": os.getloadavg(),
                                         "time": time.strftime("%Y-%m-%d %H:%M")})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

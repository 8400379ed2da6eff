"""What ``caml-seg view`` and ``caml-seg predict`` share: their Rerun and frame options, and the run
(the sink, :func:`caml_seg.viz.stream.stream`, the summary). Command-line code, so it lives here and not
in :mod:`caml_seg.viz`.

Nothing heavy is imported at module level (``caml-seg --help`` imports this)."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from caml_seg.core.errors import UsageError
from caml_seg.viz import EVERY, sinks

RERUN_HELP = ("where the recording goes: save:PATH (an .rrd file), serve (web viewer, on --bind), "
              "spawn (native viewer; needs a display)")


def point_stride(text: str) -> int | None:
    """``--point-stride``'s type: :func:`caml_seg.viz.geometry.point_stride`, its errors argparse's."""
    from caml_seg.viz.geometry import point_stride as parse

    try:
        return parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_frame_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sequences", nargs="+", metavar="SEQ", help="sequences to show (default: all)")
    p.add_argument("--every", type=int, default=EVERY, metavar="K", help="show every K-th frame (default %(default)s)")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames in all")
    p.add_argument("--point-stride", type=point_stride, default=None, metavar="P",
                   help="back-project every P-th depth pixel per axis into the 3D scene; 0 = no points; "
                        "default auto: the smallest step that keeps each cloud under 10k points")
    p.add_argument("--strips", metavar="DIR", help="also write each frame's overlays as a PNG strip with a legend")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip frames with bad files (corrupt PNG, wrong size, labels outside the class table, ...) "
                        "and report them at the end, instead of stopping at the first")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_rerun_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    g = p.add_argument_group("rerun")
    g.add_argument("--rerun", metavar="TARGET", required=required, help=RERUN_HELP)
    g.add_argument("--bind", default=sinks.BIND, metavar="ADDR",
                   help="serve: address to listen on (default 127.0.0.1, this machine only; 0.0.0.0 = all)")
    g.add_argument("--port", type=int, default=sinks.GRPC_PORT,
                   help="serve: gRPC port the viewer connects to (default %(default)s)")
    g.add_argument("--web-port", type=int, default=sinks.WEB_PORT,
                   help="serve: port of the web viewer page (default %(default)s)")
    g.add_argument("--server-memory-limit", default=sinks.MEMORY_LIMIT, metavar="SIZE",
                   help="serve: data the server keeps for late viewers; older data is dropped (default %(default)s)")
    g.add_argument("--no-wait", action="store_true",
                   help="serve: exit once every frame is sent instead of serving until Ctrl-C")


def check_counts(args) -> None:
    if args.every < 1:
        raise UsageError(f"--every must be at least 1, got {args.every}")
    if args.max_frames is not None and args.max_frames < 1:
        raise UsageError(f"--max-frames must be at least 1, got {args.max_frames}")
    if args.strips and Path(args.strips).exists() and not Path(args.strips).is_dir():
        raise UsageError(f"--strips {args.strips}: exists and is not a folder")
    if getattr(args, "size", None) is not None and args.size < 8:
        raise UsageError(f"--size must be at least 8 pixels, got {args.size}")


def model_names(paths: list[str]) -> list[str]:
    """Short, unique, entity-path-safe names: a run folder's name; ``run/teacher.pt`` →
    ``run-teacher``; ``x.pt`` → ``x``."""
    names = []
    for raw in paths:
        p = Path(raw).resolve()
        if p.is_dir():
            name = p.name
        elif p.stem in ("student", "teacher", "last", "best"):
            name = f"{p.parent.name}-{p.stem}"
        else:
            name = p.stem
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "model"
        base, k = name, 2
        while name in names:
            name = f"{base}-{k}"
            k += 1
        names.append(name)
    return names


def run_stream(args, *, dataset: str, models=(), size: int | None = None, device="cpu", dtype=None, classes=None,
               title: str) -> int:
    """Open the sink, stream the frames, close; prints a summary. Shared by view and predict."""
    import rerun as rr
    from tqdm import tqdm

    from caml_seg.data.format import DatasetReader
    from caml_seg.data.samples import SkipLog
    from caml_seg.viz.blueprint import APP_ID, default_blueprint
    from caml_seg.viz.frames import count_frames, select_sequences
    from caml_seg.viz.sinks import Sink, parse_target
    from caml_seg.viz.stream import stream

    check_counts(args)
    skips = SkipLog() if getattr(args, "skip_bad", False) else None
    reader = DatasetReader(dataset, skip_bad=skips is not None)
    if classes is not None:  # a dataset without labels: the models' class table names the predictions
        reader.info.classes = [dict(c) for c in classes]
    sequences = select_sequences(reader, args.sequences)
    total = count_frames(reader, sequences, args.every, args.max_frames)
    target = parse_target(args.rerun) if args.rerun else None

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    sink = rec = None  # --strips alone: no recording at all
    if target is not None:
        rec = rr.RecordingStream(APP_ID)
        agents = {a.role: a.name for a in reader.info.agents}
        blueprint = default_blueprint(agents, [m.name for m in models])
        sink = Sink(target, rec, blueprint, bind=args.bind, grpc_port=args.port, web_port=args.web_port,
                    memory_limit=args.server_memory_limit, log=say)
        rec.send_recording_name(f"{title}: {reader.info.name}")
    try:
        with tqdm(total=total, unit="frame", desc=title, disable=args.quiet or None, file=sys.stderr) as bar:
            stats = stream(rec, reader, sequences, size=size, every=args.every, max_frames=args.max_frames,
                           models=models, device=device, dtype=dtype, strips_dir=args.strips, point_stride=args.point_stride,
                           progress=bar.update, skips=skips)
    except BaseException:
        if sink is not None:
            sink.close(wait=False, complete=False)
        raise
    per = 1000.0 / max(stats.frames, 1)
    say(f"{stats.frames} frame(s) from {stats.sequences} sequence(s): load {stats.load_s * per:.1f} ms/frame"
        + (f", forward {stats.forward_s * per:.1f} ms/frame" if models else "")
        + (f", logging {stats.log_s * per:.1f} ms/frame" if rec is not None else "")
        + (f", strips {stats.strips_s * per:.1f} ms/frame" if args.strips else ""))
    for name, miou in stats.miou.items():
        shown = "n/a (no labelled frames)" if miou != miou else f"{100 * miou:.2f}%"
        print(f"{name}: mIoU {shown} over {stats.labeled} labelled frame(s)")
    if args.strips:
        say(f"strips: {args.strips}")
    if skips is not None:
        for exc in reader.skipped:  # frames.jsonl lines that are not valid
            skips.add((str(exc.path), exc.message), exc.path, exc.message)
        say(f"caml-seg {title}: {skips.report()}")
    if sink is not None:
        sink.close(wait=target.kind == "serve" and not args.no_wait)
    return 0

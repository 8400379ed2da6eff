"""``caml-seg experiment --sweep message=none,64,16,8,8x4``: mIoU against the bytes the drone sends.

Each *point* is one setting of the message codec (:mod:`caml_seg.models.codec`, docs/message.md):

=========  ================================================================
``none``   the uncompressed float32 map (the CAML student as the paper has it)
``C``      a bottleneck to C channels, float32 (``message_channels=C``)
``CxB``    a bottleneck to C channels, sent as B-bit codes (``message_bits=B``)
``xB``     all of the encoder's channels, as B-bit codes (no bottleneck)
=========  ================================================================

At each severity of the ground sensor (``--noise S[,S...]``) the CAML teacher is trained once per
world and seed; every point's student distils from that same teacher (the codec trains in the
student stage only), so that the students differ in their codec and nothing else. Each student is
scored on the validation and the held-out test worlds, with the drone's view from another frame
(the wrong-frame control: a student that loses nothing there does not use its message) and with
the ground robot alone. A severity is an experiment of its own under ``OUT/noise<S>`` (resumable
like any); ``OUT/sweep.json`` holds them all and the points' exact bytes per frame
(:func:`caml_seg.core.comm.message_bytes`) at the training size and at 224².

The report is a section of the results file between :func:`section_marks`, which a rerun replaces.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

from caml_seg.core.errors import UsageError
from caml_seg.data.io import write_bytes_atomic
from caml_seg.experiment import protocol
from caml_seg.experiment.protocol import Row, Run
from caml_seg.experiment.settings import ExperimentSettings

BEGIN = "<!-- message sweep: begin (caml-seg experiment --sweep message=... rewrites this section) -->"
END = "<!-- message sweep: end -->"
#: the token grammar of one point
_TOKEN = re.compile(r"^(?:none|(?P<c>[1-9][0-9]*)?(?:x(?P<b>[0-9]+))?)$")


@dataclass(frozen=True)
class Point:
    """One message setting: ``channels`` None = the encoder's own, ``bits`` None = float32."""

    channels: int | None = None
    bits: int | None = None

    @property
    def token(self) -> str:
        if self.channels is None and self.bits is None:
            return "none"
        return f"{self.channels or ''}{f'x{self.bits}' if self.bits else ''}"

    @property
    def run(self) -> str:
        """The experiment's run of this point (the uncompressed point is the protocol's ``caml``)."""
        return "caml" if self.token == "none" else f"caml_msg_{self.token}"

    @property
    def overrides(self) -> tuple[str, ...]:
        out = []
        if self.channels is not None:
            out.append(f"message_channels={self.channels}")
        if self.bits is not None:
            out.append(f"message_bits={self.bits}")
        return tuple(out)

    def label(self, full_channels: int) -> str:
        c = self.channels or full_channels
        return f"{c} ch, {'float32' if self.bits is None else f'{self.bits}-bit'}"

    def bytes(self, full_channels: int, size: int) -> int:
        from caml_seg.core.comm import message_bytes, stride32_side

        side = stride32_side(size)
        return message_bytes(self.channels or full_channels, side, side, self.bits)


def parse_points(values: str) -> list[Point]:
    """``"none,64,8x4,x4"`` → the points, the uncompressed one first (added when not listed: every
    point is read against it)."""
    from caml_seg.core.comm import MESSAGE_BITS

    points = []
    for tok in (t.strip() for t in values.split(",")):
        m = _TOKEN.match(tok)
        if not tok or not m:
            raise UsageError(f"--sweep message=...: {tok!r} is not a message setting; give none (uncompressed), C "
                             f"(C channels, float32), CxB (C channels as B-bit codes) or xB (B-bit codes, no "
                             f"bottleneck), e.g. message=none,64,16,8,8x4")
        bits = int(m["b"]) if m["b"] else None
        if bits is not None and bits not in MESSAGE_BITS:
            raise UsageError(f"--sweep message=...: {tok!r}: bits must be one of {', '.join(map(str, MESSAGE_BITS))}")
        points.append(Point(int(m["c"]) if m["c"] else None, bits))
    points = list(dict.fromkeys([Point(), *points]))
    if len(points) < 2:
        raise UsageError(f"--sweep message=...: give at least one setting besides none, got {values!r}")
    return points


def register(points: list[Point]) -> list[str]:
    """Make each point's run and rows known to the protocol (:data:`~caml_seg.experiment.protocol.RUNS`,
    ``ROW``): a student from the ``caml`` run's teacher with the point's codec, and its rows with the
    drone's view from another frame and with the ground robot alone. Returns the runs (with ``caml``)."""
    for p in points:
        if p.token == "none" or p.run in protocol.RUNS:
            continue
        protocol.RUNS[p.run] = Run("caml", p.overrides, teacher_from="caml", extra=f"message={p.token}")
        for suffix, words, agents in (("", "", None), ("_control", ", drone from another frame", "control"),
                                      ("_ground", ", ground robot alone", ["ground"])):
            row = Row(p.run + suffix, f"CAML, message {p.token}{words}", p.run, agents=agents)
            protocol.ROWS.append(row)
            protocol.ROW[row.id] = row
    return [p.run for p in points]


def full_channels(preset: str, overrides: list[str]) -> int:
    """The channels of the encoder's stride-32 map (what the uncompressed message holds)."""
    from caml_seg.models.encoders import make_encoder, stage_channels
    from caml_seg.training.train import resolve_config

    cfg = resolve_config(preset, None, {"variant": "caml"}, list(overrides))
    return int(stage_channels(make_encoder(cfg.model.encoder))["c5"])


def run_message_sweep(out: Path, points: list[Point], levels: list[float], s: ExperimentSettings,
                      backend=None) -> dict:
    """The CAML teacher and every point's student at each severity of ``levels`` (``s.noise``,
    ``s.extras`` and ``s.only`` are not read), as one task graph; returns (and writes to
    ``out/sweep.json`` as each severity finishes) the results."""
    from caml_seg.experiment.graph import InProcess, execute
    from caml_seg.experiment.protocol import (
        PRETRAIN_SEED_OFFSET,
        STAND_IN_WORLDS,
        DataSpec,
        dataset_for,
        pretrain_stand_in,
        resolve_init,
    )
    from caml_seg.experiment.runner import plan_experiment
    from caml_seg.models.metrics import json_safe

    only = register(points)
    full = full_channels(s.preset, list(s.overrides))
    init = resolve_init(s.init, s.pretrain_sequences)
    stand_in = None
    if init == "standin":
        pre = [dataset_for(DataSpec(w, s.frames, s.pretrain_sequences, s.gen_size, s.data_seed + PRETRAIN_SEED_OFFSET,
                                    s.fps), s.progress) for w in STAND_IN_WORLDS]
        stand_in = pretrain_stand_in(out, pre, s.train_size, s.pretrain_epochs, s.progress)
    size = s.train_size
    sweep = {"sweep": "message", "command": s.command, "levels": levels, "worlds": list(s.worlds),
             "seeds": list(s.seeds), "size": size, "full_channels": full,
             "results": _earlier(out / "sweep.json", levels, [p.token for p in points]),
             "points": [{"token": p.token, "run": p.run, "channels": p.channels or full, "bits": p.bits or 32,
                         "bytes": p.bytes(full, size), "bytes_224": p.bytes(full, 224),
                         "float32_bytes": Point().bytes(full, size),
                         "float32_bytes_224": Point().bytes(full, 224)} for p in points]}
    extras = tuple(f"message={p.token}" for p in points)
    plans = {f"{level:g}": plan_experiment(out / f"noise{level:g}",
                                           s.replace(noise=level, extras=extras, only=tuple(only), init=init),
                                           stand_in=stand_in, tag=f"noise {level:g}, ") for level in levels}

    def level_done(task, outputs):
        for key, plan in plans.items():
            if task in plan.tasks:
                res = plan.write(outputs)
                if plan.finished(outputs):
                    sweep["results"][key] = res
                    write_bytes_atomic(out / "sweep.json", (json.dumps(json_safe(sweep), indent=1) + "\n").encode())

    execute([t for plan in plans.values() for t in plan.tasks], backend or InProcess(s.progress), on_done=level_done,
            progress=s.progress)
    return sweep


def _earlier(path: Path, levels: list[float], tokens: list[str]) -> dict:
    """The severities of this sweep (the same points) an earlier, stopped run of it finished (kept
    until rerun)."""
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(old, dict) or old.get("sweep") != "message" or not isinstance(old.get("results"), dict):
        return {}
    if [p.get("token") for p in old.get("points", [])] != tokens:
        return {}
    return {k: v for k, v in old["results"].items() if k in {f"{lv:g}" for lv in levels}}


def is_message_sweep(results: dict) -> bool:
    return results.get("sweep") == "message"


def merge(loaded: list[tuple[Path, dict]]) -> dict:
    """One message sweep from several ``sweep.json`` (e.g. a severity per process): their severities
    side by side; they must have the same points."""
    from caml_seg.core.errors import DataError
    from caml_seg.experiment.report import join_commands

    first_path, merged = loaded[0]
    merged = json.loads(json.dumps(merged))
    for path, sw in loaded[1:]:
        if [p["token"] for p in sw.get("points", [])] != [p["token"] for p in merged["points"]]:
            raise DataError(path, f"sweeps other message settings than {first_path}: they do not merge")
        clash = set(sw["results"]) & set(merged["results"])
        if clash:
            raise DataError(path, f"holds severities {sorted(clash)} already in another of the files")
        merged["results"].update(sw["results"])
        merged["levels"] = sorted(set(merged["levels"]) | set(sw["levels"]))
        merged["command"] = join_commands([merged.get("command"), sw.get("command")])
    register(parse_points(",".join(p["token"] for p in merged["points"])))
    return merged


def table(sweep: dict) -> dict:
    """Severity → world → point token → the figures of the table (mIoU, margins: (mean, std) over seeds)."""
    from caml_seg.experiment.report import main_split, margin, summary

    out = {}
    for level, res in sweep["results"].items():
        split = main_split(res)
        s = summary(res, split)
        out[level] = {}
        for world in res["worlds"]:
            cells = {}
            for p in sweep["points"]:
                run = p["run"]
                ctl, ground = ("caml_control", "caml_ground") if run == "caml" else (f"{run}_control", f"{run}_ground")
                cells[p["token"]] = {"miou": s[run][world], "control": s[ctl][world], "ground": s[ground][world],
                                     "vs_full": margin(res, run, "caml", world, split),
                                     "vs_control": margin(res, run, ctl, world, split)}
            out[level][world] = cells
    return out


def section_lines(sweep: dict, plot: str | None, command: str) -> list[str]:
    from caml_seg.experiment.report import main_split, test_words
    from caml_seg.experiment.sweep import _cell

    first = next(iter(sweep["results"].values()))
    where = test_words(first) if main_split(first) == "test" else "validation worlds"
    size = sweep["size"]
    lines = [BEGIN, "## What the drone sends: mIoU against the message's bytes", "", f"Command: `{command}`", "",
             f"CAML students (mIoU %, {where}, mean ± sample std over seeds {sweep['seeds']}), each with the codec "
             f"of its row and all distilled from the same CAML teacher per world and seed; margins are per-seed "
             f"differences. Bytes: one message of one frame, exactly (`caml_seg.core.comm.message_bytes`), at the "
             f"training size {size}² and at 224²; × smaller is against the uncompressed float32 map at the same "
             f"size. *Another frame*: the same student given the drone's view of another frame.", ""]
    figures = table(sweep)
    heads = ["message", f"bytes at {size}²", "× smaller", "bytes at 224²", "× smaller (224²)", "CAML student",
             "− uncompressed", "drone from another frame", "− another frame", "ground robot alone"]
    for level, worlds in figures.items():
        for world, cells in worlds.items():
            lines += [f"### {world}, ground sensor severity {level}", "", "| " + " | ".join(heads) + " |",
                      "|---|" + "---:|" * (len(heads) - 1)]
            for p in sweep["points"]:
                c = cells[p["token"]]
                name = "uncompressed" if p["token"] == "none" else f"`{p['token']}`"
                lines.append(f"| {name}: {p['channels']} ch, {'float32' if p['bits'] == 32 else str(p['bits']) + '-bit'} "
                             f"| {p['bytes']:,} | {p['float32_bytes'] / p['bytes']:.0f}× | {p['bytes_224']:,} "
                             f"| {p['float32_bytes_224'] / p['bytes_224']:.0f}× | {_cell(c['miou'])} "
                             f"| {'–' if p['token'] == 'none' else _cell(c['vs_full'], True)} | {_cell(c['control'])} "
                             f"| {_cell(c['vs_control'], True)} | {_cell(c['ground'])} |")
            lines.append("")
    if plot:
        lines += [f"![mIoU against bytes per frame]({plot})", ""]
    lines.append(END)
    return lines


def write_plot(sweep: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from caml_seg.experiment.report import _savefig_atomic

    figures = table(sweep)
    fig, ax = plt.subplots(figsize=(7, 5))
    xs = [p["bytes"] for p in sweep["points"]]
    colours = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"] * 4)
    for level, worlds in figures.items():
        for world, cells in worlds.items():
            colour = next(colours)  # one per world and severity: the student solid, its control dashed
            for key, style, words in (("miou", "-o", "CAML student"), ("control", "--x", "drone from another frame")):
                m = [100 * cells[p["token"]][key][0] for p in sweep["points"]]
                e = [0 if math.isnan(s := cells[p["token"]][key][1]) else 100 * s for p in sweep["points"]]
                ax.errorbar(xs, m, yerr=e, fmt=style, capsize=3, color=colour,
                            label=f"{world}, severity {level}: {words}")
    for p, x in zip(sweep["points"], xs, strict=True):
        ax.annotate(p["token"], (x, ax.get_ylim()[0]), textcoords="offset points", xytext=(0, 4), ha="center",
                    fontsize=7, color="grey")
    ax.set_xscale("log")
    ax.set_xlabel(f"bytes per frame at {sweep['size']}² (log)")
    ax.set_ylabel("mIoU (%)")
    ax.set_title("CAML student against the size of the drone's message")
    # below the axes: inside, it covers the points at one end whichever corner it takes
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    fig.tight_layout()
    _savefig_atomic(fig, path)
    plt.close(fig)
    return path


def write_section(sweep: dict, path: Path, command: str) -> None:
    """The sweep's section in ``path`` (an earlier one replaced, else appended), its plot beside it
    as ``{stem}_message.png``."""
    from caml_seg.experiment.sweep import replace_section

    plot = write_plot(sweep, path.parent / f"{path.stem}_message.png")
    replace_section(path, BEGIN, END, section_lines(sweep, plot.name, command))

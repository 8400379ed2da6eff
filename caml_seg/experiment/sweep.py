"""``caml-seg experiment --sweep noise=0,1,2,3``: where collaboration pays as the ground sensor degrades.

At each severity of the ground robot's sensor degradation (``caml-seg generate --noise``; the
drone's camera keeps its default quality) the experiment's protocol runs on training, validation
and held-out test worlds generated at that severity, with FCN, AML, CAML and the two-robot RGB
student without KD, and the controls: each two-robot student with the ground robot alone and with
the drone's view from another frame. Every level starts from the same ImageNet stand-in (pretrained
once, on worlds of another data seed at the default severity: the stand-in is a property of the
trunks, not of the ground sensor), or as ``--init`` says. Each level is an experiment of its own under
``OUT/noise<level>`` (resumable like any), and ``OUT/sweep.json`` holds them all.

``--degrade haze:0`` (or ``dark:0``) holds a factor at its own level at every severity, so that a
sweep degrades one factor alone (:mod:`sim_worlds.degrade`); such a sweep is one of its own (its
own ``--out``, its own section and plot).

The report is a section of the results file between :data:`SWEEP_BEGIN` and :data:`SWEEP_END`
(:func:`section_marks` for a sweep with ``--degrade``), which a rerun replaces and the main
experiment's report keeps (it lies below the discussion mark).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from caml_seg.core.errors import UsageError
from caml_seg.data.io import write_bytes_atomic
from caml_seg.experiment.protocol import (
    PRETRAIN_SEED_OFFSET,
    ROW,
    RUNS,
    STAND_IN_WORLDS,
    DataSpec,
    dataset_for,
    pretrain_stand_in,
    resolve_init,
    run_wanted,
)
from caml_seg.experiment.runner import plan_experiment as plan_level
from caml_seg.experiment.settings import ExperimentSettings
from sim_worlds.degrade import MAX_LEVEL

#: the runs of every level (the extras asked for are added)
SWEEP_RUNS = ["fcn", "aml", "caml", "rgb2"]
#: the table's method columns, then its margin columns (a − b)
COLUMNS = ["fcn", "aml", "caml", "rgb2", "caml_ground", "caml_control"]
MARGINS = [("caml", "aml"), ("caml", "fcn"), ("caml", "caml_control"), ("caml", "caml_ground")]
SWEEP_BEGIN = "<!-- sweep: begin (caml-seg experiment --sweep rewrites this section) -->"
SWEEP_END = "<!-- sweep: end -->"


def degrade_text(degrade: dict | None) -> str:
    """``{"haze": 0.0}`` → ``"haze:0"`` (the ``--degrade`` form; ``""`` for none)."""
    return ",".join(f"{k}:{v:g}" for k, v in sorted((degrade or {}).items()))


def section_marks(degrade: dict | None) -> tuple[str, str]:
    """The markers of a sweep's section: each ``--degrade`` setting has a section of its own."""
    if not degrade:
        return SWEEP_BEGIN, SWEEP_END
    t = degrade_text(degrade)
    return (f"<!-- sweep with {t}: begin (caml-seg experiment --sweep with --degrade {t} rewrites this section) -->",
            f"<!-- sweep with {t}: end -->")


def _held(degrade: dict | None) -> str:
    """``", haze held at level 0"`` for titles and axis labels."""
    return "".join(f", {k} held at level {v:g}" for k, v in sorted((degrade or {}).items()))


def parse_sweep(text: str) -> tuple[str, list[float]]:
    """``"noise=0,1,2,3"`` → ``("noise", [0.0, 1.0, 2.0, 3.0])``."""
    key, sep, values = text.partition("=")
    if not sep or key.strip() != "noise":
        raise UsageError(f"--sweep takes noise=S1,S2,... (the ground sensor's degradation severities) or "
                         f"message=none,C,CxB,... (the drone's message settings), got {text!r}")
    try:
        levels = [float(v) for v in values.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--sweep noise=... must list numbers, got {values!r}") from None
    if len(levels) < 2 or len(set(levels)) != len(levels):
        raise UsageError(f"--sweep needs at least two distinct severities, got {values!r}")
    if not all(0.0 <= lv <= MAX_LEVEL for lv in levels):  # also refuses nan and inf
        raise UsageError(f"--sweep noise=... severities run from 0 to {MAX_LEVEL:g} "
                         f"(caml-seg generate --noise), got {values!r}")
    return key.strip(), sorted(levels)


def run_sweep(out: Path, levels: list[float], s: ExperimentSettings, backend=None) -> dict:
    """Run the protocol of ``s`` at every severity of ``levels`` (``s.degrade``: factors held at their
    own levels; ``s.noise`` is not read); returns (and writes to ``out/sweep.json``) every level's
    results. The runs of every level are one task graph (``backend``: how they run,
    :mod:`~caml_seg.experiment.graph`), in level order when they run one after another; a level's
    results enter sweep.json as soon as all of its runs have finished."""
    from caml_seg.experiment.graph import InProcess, execute
    from caml_seg.models.metrics import json_safe

    degrade = dict(s.degrade or {})
    done = _earlier_levels(out / "sweep.json", list(s.worlds), levels, degrade)  # a resumed sweep keeps what it had
    stand_in = None
    init = resolve_init(s.init, s.pretrain_sequences)
    if init == "standin":
        pre = [dataset_for(DataSpec(w, s.frames, s.pretrain_sequences, s.gen_size, s.data_seed + PRETRAIN_SEED_OFFSET,
                                    s.fps), s.progress) for w in STAND_IN_WORLDS]
        stand_in = pretrain_stand_in(out, pre, s.train_size, s.pretrain_epochs, s.progress)
    only = SWEEP_RUNS + [name for name, r in RUNS.items() if r.extra and run_wanted(r, s.extras)]
    sweep = {"sweep": "noise", "command": s.command, "levels": levels, "worlds": list(s.worlds),
             "seeds": list(s.seeds), "degrade": degrade, "results": {}}
    plans = {}
    for level in levels:
        if s.progress:
            print(f"\n##### ground sensor degradation: noise severity {level:g}{_held(degrade)} #####", flush=True)
        plans[f"{level:g}"] = plan_level(out / f"noise{level:g}", s.replace(noise=level, only=tuple(only), init=init),
                                         stand_in=stand_in, tag=f"noise {level:g}, ")

    def level_done(task, outputs):
        for key, plan in plans.items():
            if task in plan.tasks:
                res = plan.write(outputs)
                if plan.finished(outputs):
                    done[key] = res
                    sweep["results"] = {f"{lv:g}": done[f"{lv:g}"] for lv in levels if f"{lv:g}" in done}
                    write_bytes_atomic(out / "sweep.json", (json.dumps(json_safe(sweep), indent=1) + "\n").encode())

    execute([t for plan in plans.values() for t in plan.tasks], backend or InProcess(s.progress), on_done=level_done,
            progress=s.progress)
    return sweep


def _earlier_levels(path: Path, worlds: list[str], levels: list[float], degrade: dict) -> dict:
    """The levels of this sweep that an earlier, stopped run of it wrote to ``path`` (until they are
    rerun, a report from ``path`` still shows them)."""
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}  # written atomically, so only a file not made by a sweep; it is replaced
    if old.get("sweep") == "noise" and (old.get("degrade") or {}) != degrade:  # (before it is replaced below)
        from caml_seg.core.errors import UsageError

        raise UsageError(f"{path} is a sweep with --degrade {degrade_text(old.get('degrade')) or '(none)'}, this one "
                         f"has --degrade {degrade_text(degrade) or '(none)'}: give it another --out")
    if old.get("sweep") != "noise" or old.get("worlds") != worlds or not isinstance(old.get("results"), dict):
        return {}
    wanted = {f"{lv:g}" for lv in levels}
    return {k: v for k, v in old["results"].items() if k in wanted}


def merge_sweeps(paths) -> dict:
    """One sweep from the ``sweep.json`` of sweeps run apart (e.g. one per world, in parallel): at
    each severity their worlds side by side (:func:`~caml_seg.experiment.report.merge_loaded`); a
    severity that only some of them reached yet keeps the worlds it has."""
    from caml_seg.core.errors import DataError
    from caml_seg.experiment.report import join_commands, load_results, merge_loaded

    loaded = [(Path(p), load_results(p)) for p in paths]
    for path, sw in loaded:
        if sw.get("sweep") != "noise" or not isinstance(sw.get("results"), dict):
            raise DataError(path, "is not a sweep's sweep.json (no sweep / results): --report-from takes either "
                                  "experiments' results.json files or sweeps' sweep.json files")
    degrade = loaded[0][1].get("degrade") or {}
    for path, sw in loaded:
        if (sw.get("degrade") or {}) != degrade:
            raise DataError(path, f"is a sweep with --degrade {degrade_text(sw.get('degrade')) or '(none)'}, "
                                  f"{loaded[0][0]} one with --degrade {degrade_text(degrade) or '(none)'}: "
                                  "they do not merge")
    levels = sorted({float(k) for _, sw in loaded for k in sw["results"]})
    worlds = list(dict.fromkeys(w for _, sw in loaded for w in sw["worlds"]))
    merged = {"sweep": "noise", "command": join_commands(sw.get("command") for _, sw in loaded), "levels": levels,
              "worlds": worlds, "degrade": degrade, "seeds": sorted({s for _, sw in loaded for s in sw["seeds"]}), "results": {}}
    for level in levels:
        key = f"{level:g}"
        merged["results"][key] = merge_loaded([(p, sw["results"][key]) for p, sw in loaded if key in sw["results"]])
    return merged


def _cell(ms: tuple[float, float], signed: bool = False) -> str:
    m, s = ms
    if math.isnan(m):
        return "–"
    text = f"{100 * m:+.1f}" if signed else f"{100 * m:.1f}"
    return text if math.isnan(s) else f"{text} ± {100 * s:.1f}"


def sweep_lines(sweep: dict, plot: str | None, command: str) -> list[str]:
    from caml_seg.experiment.report import init_of, main_split, margin, summary

    degrade = sweep.get("degrade") or {}
    begin, end = section_marks(degrade)
    lines = [begin, f"## Where collaboration pays: CAML against the ground sensor's degradation{_held(degrade)}", "",
             f"Command: `{command}`", ""]
    first = next(iter(sweep["results"].values()))
    split = main_split(first)
    where = "held-out test worlds" if split == "test" else "validation worlds"
    seeds = sweep["seeds"]
    init = {"standin": "every trunk initialised from the same ImageNet stand-in, pretrained at the default severity",
            "imagenet": "every trunk initialised from torchvision's ImageNet weights",
            "scratch": "every trunk from scratch"}[init_of(first)]
    lines += [f"mIoU (%) on the {where} of each severity (trained, validated and tested at that severity, {init}; "
              f"the drone's camera unchanged), mean ± sample std over seeds {seeds}; margins are per-seed differences. "
              f"*Drone from another frame* = the CAML student given the drone's view of another frame: a student "
              f"that uses the drone loses there."
              + (" Held at every severity: " + ", ".join(f"{k} at level {v:g}" for k, v in sorted(degrade.items()))
                 + f" (`--degrade {degrade_text(degrade)}`), so that only the rest of the degradation grows with "
                   "the severity." if degrade else ""), ""]
    for world in sweep["worlds"]:
        heads = [ROW[c].label for c in COLUMNS] + [f"{ROW[a].label} − {ROW[b].label}" for a, b in MARGINS]
        lines += [f"### {world}", "", "| severity | " + " | ".join(heads) + " |", "|---:|" + "---:|" * len(heads)]
        for level, res in sweep["results"].items():
            if world not in res["worlds"]:
                continue
            s = summary(res, split)
            cells = [_cell(s[c][world]) if c in s else "–" for c in COLUMNS]
            cells += [_cell(margin(res, a, b, world, split), signed=True) for a, b in MARGINS]
            lines.append(f"| {level} | " + " | ".join(cells) + " |")
        lines.append("")
    if plot:
        lines += [f"![mIoU and margins against severity]({plot})", ""]
    lines.append(end)
    return lines


def write_sweep_plot(sweep: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from caml_seg.experiment.report import _savefig_atomic, main_split, margin, summary

    worlds = sweep["worlds"]
    fig, axes = plt.subplots(2, len(worlds), figsize=(5.5 * len(worlds), 7), squeeze=False)
    levels = [float(k) for k in sweep["results"]]
    results = list(sweep["results"].values())
    split = main_split(results[0])
    for k, world in enumerate(worlds):
        top, bottom = axes[0][k], axes[1][k]
        here = [(lv, r) for lv, r in zip(levels, results, strict=True) if world in r["worlds"]]  # levels it reached
        for c in COLUMNS:
            pts = [(lv, summary(r, split)[c][world]) for lv, r in here if c in summary(r, split)]
            m = [100 * p[1][0] for p in pts]
            e = [0 if math.isnan(p[1][1]) else 100 * p[1][1] for p in pts]
            top.errorbar([p[0] for p in pts], m, yerr=e, marker="o", capsize=3, label=ROW[c].label)
        held = _held(sweep.get("degrade"))
        top.set_title(f"{world}: mIoU against ground-sensor severity" + (f"\n({held[2:]})" if held else ""))
        top.set_ylabel(f"mIoU (%), {'held-out test' if split == 'test' else 'validation'}")
        top.legend(fontsize=7)
        for a, b in MARGINS:
            ms = [margin(r, a, b, world, split) for _, r in here]
            bottom.errorbar([lv for lv, _ in here], [100 * x[0] for x in ms], yerr=[0 if math.isnan(x[1]) else 100 * x[1] for x in ms],
                            marker="o", capsize=3, label=f"{ROW[a].label} − {ROW[b].label}")
        bottom.axhline(0, color="grey", lw=0.8)
        for ax in (top, bottom):  # severities are whole levels: no ticks between them
            ax.set_xticks([lv for lv, _ in here])
        bottom.set_xlabel("ground sensor noise severity (caml-seg generate --noise)")
        bottom.set_ylabel("margin (mIoU points)")
        bottom.legend(fontsize=7)
    fig.tight_layout()
    _savefig_atomic(fig, path)
    plt.close(fig)
    return path


def write_sweep_section(sweep: dict, path: Path, command: str) -> None:
    """Write the sweep's section into ``path`` (replacing an earlier one; appended if there is none)
    and its plot next to it as ``results_sweep.png`` (``results_sweep-haze0.png`` for ``--degrade haze:0``)."""
    degrade = sweep.get("degrade") or {}
    tag = "".join(f"-{k}{v:g}" for k, v in sorted(degrade.items()))
    plot = write_sweep_plot(sweep, path.parent / f"results_sweep{tag}.png")
    replace_section(path, *section_marks(degrade), sweep_lines(sweep, plot.name, command))


def replace_section(path: Path, begin: str, end: str, lines: list[str]) -> None:
    """``lines`` (which start with ``begin`` and end with ``end``) in place of the section between
    those marks in the results file ``path``, or appended when it has none; written atomically."""
    section = "\n".join(lines) + "\n"
    text = path.read_text() if path.exists() else "# Results on the synthetic worlds\n\n"
    if begin in text and end in text:
        before, rest = text.split(begin, 1)
        after = rest.split(end, 1)[1].lstrip("\n")
        text = before + section + ("\n" + after if after else "")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    write_bytes_atomic(path, text.encode())

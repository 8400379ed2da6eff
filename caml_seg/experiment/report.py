"""The report of ``caml-seg experiment``: mean ± std over seeds, margins, teacher gaps, per-class
tables and plots, written to docs/results.md (the text below the discussion mark is kept)."""

from __future__ import annotations

import copy
import json
import math
import statistics
from pathlib import Path

from caml_seg.data.io import write_bytes_atomic
from caml_seg.experiment.protocol import (
    MIN_TEACHER_GAP,
    PRETRAIN_SEED_OFFSET,
    ROW,
    TEST_SEED_OFFSET,
    active_rows,
)

#: the paper's mIoU (%), indoor / outdoor
PAPER = {"fcn": (51.2, 56.2), "aml": (55.9, 60.3), "caml": (60.1, 66.8), "prefusion": (59.2, 65.8)}
DISCUSSION_MARK = "<!-- discussion: text below this line is kept when the experiment rewrites the file -->"
#: (row, minus row) margins the report gives, with the paper's where it has them
MARGINS = [("caml", "aml"), ("caml", "fcn"), ("aml", "fcn"), ("prefusion", "caml"), ("prefusion", "aml"),
           ("caml", "rgb2"), ("caml_teacher", "fcn"), ("caml", "caml_control"), ("caml_aux", "caml"),
           ("caml_aux", "caml_aux_control"), ("caml", "caml_scratch"), ("caml_scratch_aux", "caml_scratch"),
           ("caml_scratch_aux", "caml_scratch_aux_control"), ("caml_reg", "caml"),
           ("caml_reg", "caml_reg_control")]


# --------------------------------------------------------------------------- report


def _mean_std(values: list[float]) -> tuple[float, float]:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return math.nan, math.nan
    return statistics.fmean(vals), (statistics.stdev(vals) if len(vals) > 1 else math.nan)  # one seed: no std


def _fmt(ms: tuple[float, float]) -> str:
    m, s = ms
    if math.isnan(m):
        return "–"
    return f"{100 * m:.1f}" if math.isnan(s) else f"{100 * m:.1f} ± {100 * s:.1f}"


def rows_of(results: dict) -> list:
    """The table's rows (:class:`Row`), in table order: those the experiment ran."""
    ids = results.get("rows")
    return [ROW[i] for i in ids] if ids else active_rows(())


def _rows(results: dict, world: str, split: str) -> dict:
    entry = results["worlds"][world]
    return entry["test"]["rows"] if split == "test" else entry["rows"]


def init_of(results: dict) -> str:
    """Where the results' runs started (``--init``): ``settings.init``, or for results written before
    it was recorded, what those versions did (the stand-in when there was one, else scratch)."""
    settings = results.get("settings", {})
    if settings.get("init"):
        return settings["init"]
    return "standin" if "pretrain" in results or settings.get("pretrain_sequences", 0) > 0 else "scratch"


def start_text(results: dict) -> str:
    """The report's sentence on where every trunk started."""
    init = init_of(results)
    scratch = (" (the *from scratch* rows excepted)"
               if any(r.run.startswith("caml_scratch") for r in rows_of(results)) else "")
    if init == "imagenet":
        w = results.get("imagenet", {})
        return (f"Start: every trunk from torchvision's ImageNet weights (`{w.get('torchvision', 'ImageNet')}`, "
                f"`encoder_weights=imagenet`; depth trunks with conv1's RGB mean){scratch}.")
    if init == "standin":
        st = results.get("settings", {})
        return (f"Start: every trunk from the ImageNet stand-in (`caml-seg pretrain` on both robots' views of "
                f"{st.get('pretrain_sequences', '?')} sequences per world of data seed {st.get('data_seed', 0)} + "
                f"{PRETRAIN_SEED_OFFSET}, "
                f"{st.get('pretrain_epochs', '?')} epochs; depth trunks with conv1's RGB mean){scratch}, not from "
                "ImageNet.")
    return "Start: every trunk from scratch (random initialisation)."


def has_test(results: dict) -> bool:
    return all("test" in e for e in results["worlds"].values())


def test_words(results: dict) -> str:
    """What the test rows are: held-out generated worlds, or the test blocks of a ``--data`` dataset."""
    return "test time blocks" if results.get("settings", {}).get("data") else "held-out test worlds"


def main_split(results: dict) -> str:
    """The split the headline table, margins, plots and per-class tables use: ``test`` when every
    world has the held-out test set, else ``val``."""
    return "test" if has_test(results) else "val"


def summary(results: dict, split: str = "val") -> dict:
    """Row id → world → (mean, std) of mIoU over seeds, on the validation or the held-out test set."""
    return {
        row.id: {w: _mean_std([r["miou"] for r in _rows(results, w, split).get(row.id, [])])
                 for w in results["worlds"]}
        for row in rows_of(results)
    }


def margin(results: dict, a: str, b: str, world: str, split: str) -> tuple[float, float]:
    """Mean ± std over seeds of the per-seed difference a − b (paired by seed)."""
    ra, rb = _rows(results, world, split).get(a, []), _rows(results, world, split).get(b, [])
    return _mean_std([x["miou"] - y["miou"] for x, y in zip(ra, rb)])


def write_plots(results: dict, folder: Path, stem: str = "results") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    split = main_split(results)
    s = summary(results, split)
    rows = rows_of(results)
    worlds = list(results["worlds"])
    fig, ax = plt.subplots(figsize=(max(9, 0.6 * len(rows)), 4.6))
    width = 0.8 / len(worlds)
    for k, w in enumerate(worlds):
        means = [100 * s[r.id][w][0] for r in rows]
        stds = [0.0 if math.isnan(s[r.id][w][1]) else 100 * s[r.id][w][1] for r in rows]
        ax.bar([i + k * width for i in range(len(rows))], means, width, yerr=stds, capsize=3, label=w)
    ax.set_xticks([i + width * (len(worlds) - 1) / 2 for i in range(len(rows))])
    ax.set_xticklabels([r.label for r in rows], rotation=30, ha="right", fontsize=7)
    ax.set_ylabel((test_words(results) if split == "test" else "validation") + " mIoU (%)")
    ax.set_title(f"mIoU, mean ± std over seeds {results['seeds']}")
    ax.legend()
    fig.tight_layout()
    bar = folder / f"{stem}_bar.png"  # named after the report: two reports in one folder keep their own
    _savefig_atomic(fig, bar)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(worlds), figsize=(5 * len(worlds), 3.6), squeeze=False)
    for ax, w in zip(axes[0], worlds, strict=True):
        for name, runs in results["worlds"][w]["curves"].items():
            pts = [(ep, m) for st, ep, m in runs[0] if st == "student" and m is not None]
            if pts:
                ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], label=name)
        ax.set_title(f"{w}: student val mIoU per epoch (seed {results['seeds'][0]})")
        ax.set_xlabel("epoch")
        ax.set_ylabel("mIoU (%)")
        if ax.lines:
            ax.legend(fontsize=8)
        else:  # a results file without per-epoch metrics (e.g. written by hand)
            ax.text(0.5, 0.5, "no per-epoch metrics recorded", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    curves = folder / f"{stem}_curves.png"
    _savefig_atomic(fig, curves)
    plt.close(fig)
    return [bar, curves]


def _savefig_atomic(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    write_bytes_atomic(path, buf.getvalue())


def _table(results: dict, s: dict, worlds: list[str]) -> list[str]:
    lines = ["| method | " + " | ".join(worlds) + " | paper (indoor / outdoor) |",
             "|---|" + "---:|" * len(worlds) + "---:|"]
    for row in rows_of(results):
        p = PAPER.get(row.id)
        lines.append(f"| {row.label} | " + " | ".join(_fmt(s[row.id][w]) for w in worlds)
                     + f" | {f'{p[0]} / {p[1]}' if p else '–'} |")
    return lines


def _margins(results: dict, worlds: list[str], split: str) -> list[str]:
    have = {r.id for r in rows_of(results)}
    where = test_words(results) if split == "test" else "validation"
    lines = [f"Margins (mIoU points, {where}, per-seed differences, mean ± std; the paper's where it has them):", "",
             "| comparison | " + " | ".join(worlds) + " | paper indoor / outdoor |",
             "|---|" + "---:|" * len(worlds) + "---:|"]
    for a, b in MARGINS:
        if a not in have or b not in have:
            continue
        cells = []
        for w in worlds:
            m, sd = margin(results, a, b, w, split)
            cells.append("–" if math.isnan(m) else f"{100 * m:+.1f}" + ("" if math.isnan(sd) else f" ± {100 * sd:.1f}"))
        paper = (f"{PAPER[a][0] - PAPER[b][0]:+.1f} / {PAPER[a][1] - PAPER[b][1]:+.1f}"
                 if a in PAPER and b in PAPER else "–")
        lines.append(f"| {ROW[a].label} − {ROW[b].label} | " + " | ".join(cells) + f" | {paper} |")
    return lines


def _gaps(results: dict, worlds: list[str]) -> list[str]:
    from caml_seg.experiment.protocol import GAPS

    lines = []
    for w in worlds:
        for seed, gaps in zip(results["seeds"], results["worlds"][w].get("gaps", []), strict=False):
            for run, gap in gaps.items():
                teacher, twin = GAPS[run]
                flag = " **(under 2 points: little to distil)**" if gap < MIN_TEACHER_GAP else ""
                lines.append(f"| {w} | {seed} | {ROW[teacher].label} − {ROW[twin].label} | {100 * gap:+.1f}{flag} |")
    if not lines:
        return []
    return ["Teacher − its student's CE-only twin, validation mIoU points (checked before the report; a "
            "teacher no better than the twin has nothing to distil):", "",
            "| world | seed | comparison | gap |", "|---|---:|---|---:|", *lines, ""]


def write_report(results: dict, path: Path, command: str) -> None:
    split = main_split(results)
    s = summary(results, split)
    rows = rows_of(results)
    worlds = list(results["worlds"])
    seeds = "mean ± std over seeds" if len(results["seeds"]) > 1 else "one seed (no std)"
    elapsed = results.get("elapsed_s")
    data = results.get("settings", {}).get("data")
    lines = [f"# Results on {Path(data).name}" if data else "# Results on the synthetic worlds", "",
             "Generated by `caml-seg experiment` (do not edit above the discussion mark; rerun instead).", "",
             f"Command: `{command}`", "",
             f"Settings: {json.dumps(results['settings'])}; seeds {results['seeds']}"
             + (f"; wall time {elapsed / 60:.0f} min (of the last invocation: a rerun skips the runs already "
                "finished)." if elapsed else "; (partial: still running)."), "", start_text(results), ""]
    if split == "test" and data:
        lines += [f"**Test time blocks** of `{Path(data).name}` (`split=time_blocks`: never trained on, never used to "
                  f"select an epoch): mIoU (%), {seeds}, dataset-level confusion matrix (ignore = 255).", ""]
    elif split == "test":
        sizes = ", ".join(f"{w}: `{Path(results['worlds'][w]['test']['data']).name}`" for w in worlds)
        lines += [f"**Held-out test worlds** ({sizes}; generated with data seed "
                  f"{results['settings'].get('data_seed', 0)} + {TEST_SEED_OFFSET}, never trained or validated on, "
                  f"every frame): mIoU (%), {seeds}, dataset-level confusion matrix (ignore = 255).", ""]
    else:
        lines += [f"Validation mIoU (%), {seeds}, dataset-level confusion matrix (ignore = 255).", ""]
    lines += _table(results, s, worlds)
    if split == "test":
        lines += ["", f"Validation mIoU (%) (the validation {'blocks' if data else 'worlds'}, which also select each "
                      "model's best epoch), "
                      f"{seeds}:", "", *_table(results, summary(results, "val"), worlds)]
    lines += ["", *_margins(results, worlds, split), "", *_gaps(results, worlds)]
    lines += [f"![mIoU per method]({path.stem}_bar.png)", "", f"![training curves]({path.stem}_curves.png)", ""]
    where = test_words(results) if split == "test" else "validation"
    for w in worlds:
        names = results["worlds"][w]["classes"]
        by_row = _rows(results, w, split)
        lines += [f"## Per-class IoU (%), {w}, {where}, mean over seeds", "",
                  "| class | " + " | ".join(r.label for r in rows) + " |", "|---|" + "---:|" * len(rows)]
        world_ids = results["worlds"][w].get("world_classes")  # None in results.json written before it
        marked = False
        for c, cname in enumerate(names):
            cells = []
            for row in rows:
                vals = [r["iou"][c] for r in by_row.get(row.id, [])]
                cells.append(_fmt(_mean_std(vals)).split(" ±")[0])
            defined = any(cell != "–" for cell in cells)
            if world_ids is None and not defined:
                continue  # older results: classes of the other world never occur here
            if world_ids is not None and c not in world_ids and not defined:
                continue  # a class of the other world that no row predicts
            star = world_ids is not None and c not in world_ids
            marked |= star
            lines.append(f"| {cname}{' *' if star else ''} | " + " | ".join(cells) + " |")
        if marked:
            lines += ["", f"Classes marked * are not in the {w} world but are predicted (counted in mIoU)."]
        lines.append("")
    keep = ""
    if path.exists() and DISCUSSION_MARK in path.read_text():
        keep = path.read_text().split(DISCUSSION_MARK, 1)[1]
    text = "\n".join(lines) + "\n" + DISCUSSION_MARK + (keep or "\n\n## Discussion\n\n(to be written)\n")
    write_bytes_atomic(path, text.encode())


def load_results(path) -> dict:
    """A results file (an experiment's ``results.json`` or a sweep's ``sweep.json``) as a dict."""
    from caml_seg.core.errors import DataError

    path = Path(path)
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(path, f"cannot be read as an experiment's results.json ({exc})") from None
    if not isinstance(res, dict):
        raise DataError(path, "is not an experiment's results.json (not a JSON object)")
    return res


def join_commands(commands) -> str:
    """The commands of results merged from runs made apart, each once and in order, joined by
    " ; " (a command that is itself such a join counts as its parts)."""
    return " ; ".join(dict.fromkeys(part for c in commands if c for part in c.split(" ; ")))


def merge_results(paths) -> dict:
    """One results dict from the ``results.json`` of experiments run apart (e.g. one per world, in
    parallel): their worlds side by side. They must share settings and rows."""
    return merge_loaded([(Path(p), load_results(p)) for p in paths])


def merge_loaded(items: list[tuple[Path, dict]]) -> dict:
    """:func:`merge_results` of results already read, each with the file it came from."""
    from caml_seg.core.errors import DataError

    merged = None
    first = items[0][0] if items else None
    for path, res in items:
        if "worlds" not in res or "settings" not in res:
            raise DataError(path, "is not an experiment's results.json (no worlds / settings)")
        if merged is None:
            merged = copy.deepcopy(res)
            continue
        for key in ("settings", "rows"):
            if _comparable(res, key) != _comparable(merged, key):
                raise DataError(path, f"its {key} differ from {first}'s: these experiments do not compare")
        clash = set(res["worlds"]) & set(merged["worlds"])
        if clash:
            raise DataError(path, f"holds world(s) {sorted(clash)} already in another of the files")
        merged["worlds"].update(res["worlds"])
        merged["seeds"] = sorted(set(merged["seeds"]) | set(res["seeds"]))
        merged["command"] = join_commands([merged.get("command"), res.get("command")])
        if "elapsed_s" in merged or "elapsed_s" in res:
            merged["elapsed_s"] = max(merged.get("elapsed_s") or 0, res.get("elapsed_s") or 0) or None
    return merged


def _comparable(results: dict, key: str):
    """``results[key]`` as merging compares it: settings with their ``init`` (:func:`init_of`), which
    the results of earlier versions do not record."""
    value = results.get(key)
    if key == "settings" and isinstance(value, dict):
        value = {**value, "init": init_of(results)}
    return value

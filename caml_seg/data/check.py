"""``caml-seg check-data``: validate a dataset against DESIGN.md §3 and report every problem."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from caml_seg.data.format import (
    IGNORE_INDEX,
    DatasetInfo,
    image_path,
    read_png,
    validate_frame,
    validate_info,
)
from caml_seg.errors import DataError


@dataclass(frozen=True)
class Problem:
    path: Path
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}"


@dataclass
class CheckSummary:
    sequences: int = 0
    frames: int = 0
    images: int = 0
    labeled: int = 0


def check_dataset(
    root: str | Path, summary: CheckSummary | None = None, progress: Callable[[int], None] | None = None
) -> list[Problem]:
    """Every problem found in the dataset at ``root`` (an empty list means it is clean).

    ``progress``, if given, is called with the number of frames just checked.
    """
    root = Path(root)
    summary = summary if summary is not None else CheckSummary()
    info_path = root / "dataset.json"
    if not root.is_dir():
        return [Problem(root, "dataset folder does not exist")]
    try:
        obj = json.loads(info_path.read_text())
    except FileNotFoundError:
        return [Problem(info_path, "missing: not a caml-seg dataset folder")]
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        return [Problem(info_path, f"is not valid JSON ({exc})")]
    problems = [Problem(info_path, p) for p in validate_info(obj)]
    if problems:
        return problems
    info = DatasetInfo.from_dict(obj, info_path)
    for sequence in info.sequences:
        seq_dir = root / sequence
        if not seq_dir.is_dir():
            problems.append(Problem(seq_dir, "sequence listed in dataset.json but its folder is absent"))
            continue
        summary.sequences += 1
        problems += _check_sequence(root, sequence, info, summary, progress)
    return problems


def _check_sequence(
    root: Path,
    sequence: str,
    info: DatasetInfo,
    summary: CheckSummary,
    progress: Callable[[int], None] | None,
) -> list[Problem]:
    frames_path = root / sequence / "frames.jsonl"
    try:
        text = frames_path.read_text()
    except FileNotFoundError:
        return [Problem(frames_path, "missing")]
    except UnicodeDecodeError:
        return [Problem(frames_path, "is not UTF-8 text")]
    problems: list[Problem] = []
    names = [a.name for a in info.agents]
    modalities = {a.name: a.modalities for a in info.agents}
    sizes: dict[str, tuple[int, int]] = {}  # agent -> (H, W) of its first image
    seen_index: dict[int, int] = {}
    num_classes = info.num_classes
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        where = f"line {lineno}"
        try:
            frame = json.loads(line)
        except json.JSONDecodeError as exc:
            problems.append(Problem(frames_path, f"{where} is not valid JSON ({exc.msg})"))
            continue
        frame_problems = validate_frame(frame, names)
        if frame_problems:
            problems += [Problem(frames_path, f"{where}: {p}") for p in frame_problems]
            continue
        if frame["index"] in seen_index:
            problems.append(
                Problem(frames_path, f"{where}: index {frame['index']} repeats line {seen_index[frame['index']]}")
            )
        seen_index[frame["index"]] = lineno
        summary.frames += 1
        for agent, entry in frame["agents"].items():
            frame_size = None
            found_modality = False
            for kind in (*modalities[agent], "label"):
                primary = image_path(root, sequence, agent, kind, entry["file"])
                clean = image_path(root, sequence, agent, kind, entry["file"], clean=True)
                if not primary.exists():
                    # A modality missing at a frame has no file; a clean copy without its
                    # primary image, though, means the primary was lost.
                    if kind != "label" and clean.exists():
                        problems.append(Problem(primary, "missing (its clean copy exists)"))
                    continue
                found_modality |= kind != "label"
                for path in (primary, clean) if kind != "label" else (primary,):
                    if path is clean and not path.exists():
                        continue
                    try:
                        img = read_png(path, kind)
                    except DataError as exc:
                        problems.append(Problem(path, exc.message))
                        continue
                    summary.images += 1
                    shape = img.shape[:2]
                    expected = sizes.setdefault(agent, shape)
                    frame_size = frame_size or shape
                    if shape != frame_size:
                        problems.append(Problem(path, f"size {_wh(shape)} differs from this frame's other images {_wh(frame_size)}"))
                    elif shape != expected:
                        problems.append(Problem(path, f"size {_wh(shape)} differs from this agent's first frame {_wh(expected)}"))
                    if kind == "label":
                        summary.labeled += agent == info.ego
                        bad = np.unique(img[(img >= num_classes) & (img != IGNORE_INDEX)])
                        if bad.size:
                            problems.append(
                                Problem(path, f"label ids {bad.tolist()} are outside the class table (0..{num_classes - 1}, 255 = ignore)")
                            )
            if not found_modality:
                problems.append(
                    Problem(
                        root / sequence / agent,
                        f"{where}: agent '{agent}' is listed at frame {frame['index']} but none of its "
                        f"{'/'.join(modalities[agent])} images '{entry['file']}.png' exist",
                    )
                )
        if progress is not None:
            progress(1)
    return problems


def _wh(shape: tuple[int, int]) -> str:
    return f"{shape[1]}x{shape[0]}"

"""Stream a dataset (and, optionally, models' predictions) into a Rerun recording, frame by frame.

``caml-seg view`` calls :func:`stream` with no models, ``caml-seg predict`` with some. Nothing is
kept across frames but the running confusion matrices and timings: images are read, logged and
dropped one frame at a time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from caml_seg.data.format import DatasetReader
from caml_seg.viz import EVERY
from caml_seg.viz import entities as ent
from caml_seg.viz import strips as st
from caml_seg.viz.frames import Frame, camera_centers, iter_frames, model_batch, registered
from caml_seg.viz.geometry import auto_stride, confusion_counts, error_map

#: The robot whose view the models segment (caml_seg.models.segmenter.EGO).
EGO = "ground"
#: Gap left on the time timeline between one sequence and the next, in seconds.
SEQUENCE_GAP_S = 1.0


@dataclass
class NamedModel:
    name: str
    model: object  # a torch module: model(inputs, present) -> logits (B, C, H, W)
    info: dict = field(default_factory=dict)


@dataclass
class StreamStats:
    frames: int = 0
    sequences: int = 0
    load_s: float = 0.0
    forward_s: float = 0.0
    log_s: float = 0.0
    strips_s: float = 0.0
    miou: dict = field(default_factory=dict)  # model → dataset-level mIoU over the frames logged
    labeled: int = 0  # frames with a ground-truth label for the ego robot
    per_frame: list = field(default_factory=list)  # (load, forward, logging) seconds of each frame


def log_static(rec, reader: DatasetReader, models: Sequence[NamedModel]) -> None:
    ent.log_classes(rec, reader.info.classes)
    ent.log_world_axes(rec)
    if models:
        ent.log_error_classes(rec, EGO)
        ent.log_series_styles(rec, [m.name for m in models])


def log_sequence(rec, reader: DatasetReader, sequence: str, frames: int) -> None:
    """What is known of a whole sequence up front: its robots' trajectories."""
    ent.log_sequence_start(rec, sequence, frames)
    for role, centers in camera_centers(reader, sequence).items():
        ent.log_trajectory(rec, role, centers)


def log_robot(rec, frame: Frame, role: str, classes: np.ndarray | None, point_stride: int | None) -> list[str]:
    """A robot's images, camera and point clouds at this frame; returns the entities logged.
    ``point_stride`` None picks one that keeps each cloud under 10k points; 0 logs no cloud."""
    a = frame.agents[role]
    logged = []
    if a.rgb is not None:
        logged.append(ent.log_rgb(rec, role, a.rgb))
    if a.depth_mm is not None:
        logged.append(ent.log_depth(rec, role, a.depth_mm) if a.depth_kind == "mm"
                      else ent.log_depth(rec, role, a.depth, meter=1.0))
    if a.label is not None:
        logged.append(ent.log_label(rec, role, a.label))
    logged.append(ent.log_camera(rec, role, a.K, a.T_world_cam, a.resolution))
    if a.depth_mm is not None and point_stride != 0 and a.depth_kind == "mm":  # no cloud from a relative estimate
        stride = point_stride or auto_stride(a.depth_mm.shape)
        logged += ent.log_points(rec, role, a.depth, a.K, a.T_world_cam, a.rgb, classes, stride=stride)
    return logged


def log_frame(rec, frame: Frame, preds: dict, errors: dict, mious: dict, running: dict,
              point_stride: int | None) -> list[str]:
    """Everything of one frame: predictions, errors, mIoU points, both robots; returns the
    entities logged (the caller clears those of the previous frame that are not among them)."""
    shown = []
    for name, pred in preds.items():
        shown.append(ent.log_prediction(rec, EGO, name, pred))
        if name in errors:
            shown.append(ent.log_error(rec, EGO, name, errors[name]))
        if not np.isnan(mious.get(name, np.nan)):
            ent.log_miou(rec, name, mious[name])
            ent.log_miou(rec, name, running[name], running=True)
    for role, agent in frame.agents.items():
        classes = agent.label
        if classes is None and role == EGO and preds:
            classes = next(iter(preds.values()))
        shown += log_robot(rec, frame, role, classes, point_stride)
    return shown


def predict(models: Sequence[NamedModel], frame: Frame, size: int, device, dtype=None,
            plane_z: float | None = None) -> dict[str, np.ndarray]:
    """model name → (S, S) uint8 class ids for the ego robot's view, computed under autocast to
    ``dtype`` (None: fp32; see caml_seg.core.precision). A model whose ``info["register_aerial"]`` is
    ``ground_plane`` sees the drone registered through the plane ``z = plane_z``."""
    import torch

    from caml_seg.core import precision

    batches = {}
    out = {}
    with torch.inference_mode(), precision.autocast(torch.device(device), dtype):
        for nm in models:
            mode = nm.info.get("register_aerial") or "none"
            if mode not in batches:
                batch = model_batch(frame if mode == "none" else registered(frame, plane_z, EGO), size)
                batches[mode] = ({r: {m: x.to(device) for m, x in d.items()} for r, d in batch["inputs"].items()},
                                 {r: {m: x.to(device) for m, x in d.items()} for r, d in batch["present"].items()})
            logits = nm.model(*batches[mode])
            out[nm.name] = logits.argmax(dim=1)[0].to("cpu", torch.uint8).numpy()
    return out


def depth_tile(depth: np.ndarray) -> np.ndarray:
    """Depth (any unit, larger = farther) as a turbo colour map (near = blue), invalid pixels black."""
    d = depth.astype(np.float32)
    valid = d > 0
    lo, hi = (np.percentile(d[valid], [1, 99]) if valid.any() else (0.0, 1.0))
    norm = np.clip((d - lo) / max(hi - lo, 1e-3), 0, 1)
    rgb = cv2.cvtColor(cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def strip_tiles(frame: Frame, lut: np.ndarray, preds: dict, errors: dict, mious: dict) -> list:
    """input | GT | each model | each error (predict), or rgb | depth | GT per robot (view)."""
    tiles = []
    if preds:
        g = frame.agents[EGO]
        tiles.append((f"input ({g.name})", g.rgb))
        if g.label is not None:
            tiles.append(("ground truth", st.colorize(g.label, lut)))
        for name, pred in preds.items():
            score = mious.get(name)
            title = name if score is None or np.isnan(score) else f"{name}  mIoU {100 * score:.1f}"
            tiles.append((title, st.colorize(pred, lut)))
        for name, err in errors.items():
            tiles.append((f"error {name}", st.error_tile(g.rgb, err)))
        return tiles
    for role in ("ground", "aerial"):
        a = frame.agents.get(role)
        if a is None:
            continue
        if a.rgb is not None:
            tiles.append((f"{a.name} rgb", a.rgb))
        if a.depth_mm is not None:
            tiles.append((f"{a.name} depth", depth_tile(a.depth)))
        if a.label is not None:
            tiles.append((f"{a.name} labels", st.colorize(a.label, lut)))
    return tiles



def stream(rec, reader: DatasetReader, sequences: Sequence[str], *, size: int | None = None, every: int = EVERY,
           max_frames: int | None = None, models: Sequence[NamedModel] = (), device="cpu", dtype=None,
           strips_dir: str | Path | None = None, point_stride: int | None = None,
           progress: Callable[[int], None] | None = None, skips=None) -> StreamStats:
    """Log ``sequences`` of ``reader`` into ``rec``; with ``models``, their predictions too
    (then ``size`` is required: the side the models run at). ``rec=None`` logs nothing (for
    ``--strips`` alone). ``skips``: a SkipLog that counts frames with bad files instead of raising
    (see :func:`~caml_seg.viz.frames.iter_frames`). Without ``models`` torch is not imported."""
    if models:
        import torch

        from caml_seg.models.metrics import ConfusionMatrix
    if models and size is None:
        raise ValueError("predictions need a model input size")
    plane_z = None
    if any((nm.info.get("register_aerial") or "none") != "none" for nm in models):
        from caml_seg.data.register import ground_plane_z

        plane_z = ground_plane_z(reader.info, reader.root)
    num_classes = reader.info.num_classes
    lut = st.palette(reader.info.classes)
    totals = {nm.name: ConfusionMatrix(num_classes) for nm in models}
    stats = StreamStats()
    if strips_dir is not None:
        Path(strips_dir).mkdir(parents=True, exist_ok=True)

    t = time.perf_counter()
    if rec is not None:
        log_static(rec, reader, models)
    stats.log_s += time.perf_counter() - t

    current, seq_start, offset, last = None, 0.0, 0.0, 0.0
    last_shown: list[str] = []  # entities logged at the previous frame: cleared if absent now
    frames = iter_frames(reader, sequences, size=size, every=every, max_frames=max_frames, skips=skips)
    while True:
        t0 = time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            break
        t1 = time.perf_counter()
        stats.load_s += t1 - t0

        new_sequence = frame.sequence != current
        if new_sequence:
            if current is not None:
                offset = last + SEQUENCE_GAP_S
            current, seq_start = frame.sequence, frame.time
            stats.sequences += 1
        last = offset + frame.time - seq_start

        ego = frame.agents.get(EGO)
        preds = predict(models, frame, size, device, dtype, plane_z) if models and ego is not None and ego.rgb is not None else {}
        t2 = time.perf_counter()
        stats.forward_s += t2 - t1

        label = ego.label if ego is not None else None
        errors, mious, running = {}, {}, {}
        if label is not None:
            stats.labeled += 1
            for name, pred in preds.items():
                errors[name] = error_map(pred, label)
                cm = ConfusionMatrix(num_classes)
                cm.matrix += torch.from_numpy(confusion_counts(pred, label, num_classes))
                totals[name].merge(cm)
                mious[name] = cm.compute()["miou"]
                running[name] = totals[name].compute()["miou"]
        if rec is not None:
            ent.set_frame_time(rec, stats.frames, last)
            if new_sequence:
                log_sequence(rec, reader, frame.sequence, len(reader.frames(frame.sequence)))
            shown = log_frame(rec, frame, preds, errors, mious, running, point_stride)
            for entity in sorted(set(last_shown) - set(shown)):
                ent.clear(rec, entity)
            last_shown = shown
        t3 = time.perf_counter()
        stats.log_s += t3 - t2
        stats.per_frame.append((t1 - t0, t2 - t1, t3 - t2))

        if strips_dir is not None:
            tiles = strip_tiles(frame, lut, preds, errors, mious)
            if tiles:
                shown_ids = set()
                for img in [*preds.values(), *(a.label for a in frame.agents.values() if a.label is not None)]:
                    shown_ids.update(np.unique(img).tolist())
                legend = [c for c in reader.info.classes if c["id"] in shown_ids] or reader.info.classes
                img = st.render_strip(tiles, legend, caption=f"{frame.sequence}  frame {frame.index}")
                st.write_png(Path(strips_dir) / f"{frame.sequence}_{frame.index:06d}.png", img)
            stats.strips_s += time.perf_counter() - t3
        stats.frames += 1
        if progress is not None:
            progress(1)
    stats.miou = {name: cm.compute()["miou"] for name, cm in totals.items()}
    return stats

"""CoPeD ROS1 bags → caml-seg dataset (``caml-seg import-coped``; docs/coped.md).

Two streaming passes over the bags, so that memory stays flat whatever their size:

1. **scan**: header stamps of every image message (read from the first bytes of the raw message,
   nothing decoded), the odometry tracks, the ground camera_info, the size of the first aerial image.
2. **plan**: pairing by nearest stamp with :func:`caml_seg.data.pairing.pair_by_stamp` (ground colour ↔
   depth, ground ↔ aerial), poses interpolated to the image stamps, labels matched to frames.
3. **write**: the bags are streamed again; each planned frame's messages are handed to a pool of
   worker processes that decode, check and encode its images and write them atomically, and the frame's
   ``frames.jsonl`` line is appended through :class:`DatasetWriter` in index order once its images
   exist. A rerun resumes after the last complete frame.

Frame index = position of the ground colour image among that topic's messages in the sequence's
bags (bags in start-time order), so dropped frames leave gaps and labels can name frames by index.
"""

from __future__ import annotations

import math
import os
import pickle
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from caml_seg.coped.bags import BagInfo, Topics, check_topics, find_bags, group_sequences, iter_messages
from caml_seg.coped.calibration import D435_SOURCE, d435_default, load_intrinsics
from caml_seg.coped.geometry import DEFAULT_T_BODY_CAM, interpolate_poses
from caml_seg.coped.images import PNG_ENCODERS, CorruptImage, decode_color, depth_png, encode_rgb_png
from caml_seg.coped.labels import (
    UNLABELED_CLASSES,
    find_class_map,
    label_folder,
    load_class_map,
    match_labels,
)
from caml_seg.data.format import IGNORE_INDEX, DatasetWriter, image_path, read_png
from caml_seg.data.pairing import pair_by_stamp
from caml_seg.errors import DataError, UsageError

DEFAULT_MAX_DT = 1.0 / 30.0
#: poses are interpolated only between odometry samples at most this far apart (no extrapolation).
MAX_POSE_GAP_S = 0.5
_HEADER_STAMP = struct.Struct("<II")  # std_msgs/Header: uint32 seq, then time (uint32 sec, uint32 nsec)


@lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC)


def deserialize(raw: bytes, msgtype: str):
    """A ROS1 message; CorruptImage when the bytes do not parse as ``msgtype``."""
    try:
        return typestore().deserialize_ros1(raw, msgtype)
    except Exception as exc:  # rosbags raises assorted errors (struct, index, assertion) on bad bytes
        raise CorruptImage(f"message does not deserialize as {msgtype} ({type(exc).__name__})") from None


_U32 = struct.Struct("<I")
_HEADER_START = struct.Struct("<IIII")  # seq, stamp.sec, stamp.nsec, len(frame_id)
_POSE = struct.Struct("<7d")  # position x y z, orientation x y z w
#: nav_msgs/Odometry after its two strings: Pose (7 float64), its covariance (36), Twist (6), covariance (36).
_ODOM_TAIL = 8 * (7 + 36 + 6 + 36)


def parse_odometry(raw: bytes) -> tuple[int, str, str, tuple[float, float, float], tuple[float, float, float, float]]:
    """``(stamp_ns, frame_id, child_frame_id, position, orientation xyzw)`` of a serialized ROS1
    nav_msgs/Odometry, read in place (what ``deserialize`` gives, ~25x faster); CorruptImage when
    the bytes are too short for it or its strings are not UTF-8."""
    try:
        _, sec, nsec, n = _HEADER_START.unpack_from(raw, 0)
        pos = _HEADER_START.size + n
        frame_id = bytes(raw[_HEADER_START.size : pos]).decode()
        (m,) = _U32.unpack_from(raw, pos)
        child = bytes(raw[pos + 4 : pos + 4 + m]).decode()
        pos += 4 + m
        if len(raw) < pos + _ODOM_TAIL:
            raise ValueError("short")
        v = _POSE.unpack_from(raw, pos)
    except (struct.error, ValueError) as exc:  # UnicodeDecodeError is a ValueError
        raise CorruptImage(f"message does not deserialize as nav_msgs/msg/Odometry ({type(exc).__name__})") from None
    return sec * 1_000_000_000 + nsec, frame_id, child, v[:3], v[3:]


def header_stamp_ns(raw: bytes) -> int:
    """``header.stamp`` of a serialized stamped ROS1 message in ns; −1 when the message is too short."""
    if len(raw) < 12:
        return -1
    sec, nsec = _HEADER_STAMP.unpack_from(raw, 4)
    return sec * 1_000_000_000 + nsec


# --------------------------------------------------------------------------- options and results


@dataclass
class ImportOptions:
    bags: Path
    out: Path
    ground: str
    aerial: str
    labels: Path | None = None
    classes: Path | None = None
    max_dt: float = DEFAULT_MAX_DT
    stride: int = 1
    aerial_intrinsics: Path | None = None
    aerial_clock_offset: float = 0.0
    #: pose of the aerial robot's odometry frame in the ground robot's (= the world); None: unaligned.
    T_world_aerial_odom: np.ndarray | None = None
    T_body_cam_ground: np.ndarray = field(default_factory=lambda: DEFAULT_T_BODY_CAM.copy())
    T_body_cam_aerial: np.ndarray = field(default_factory=lambda: DEFAULT_T_BODY_CAM.copy())
    topics: dict[str, str] = field(default_factory=dict)  # overrides of Topics.coped()
    name: str | None = None
    workers: int = field(default_factory=lambda: min(4, os.cpu_count() or 1))
    png_encoder: str = PNG_ENCODERS[0]
    progress: bool = True


@dataclass
class Odometry:
    stamps_ns: np.ndarray
    positions: np.ndarray
    quats: np.ndarray
    frame_id: str = ""
    child_frame_id: str = ""

    def poses(self, query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return interpolate_poses(self.stamps_ns, self.positions, self.quats, query_ns, int(MAX_POSE_GAP_S * 1e9))

    def span(self) -> str:
        return _span(self.stamps_ns)


@dataclass
class SequenceScan:
    name: str
    folder: Path
    ground_bags: list[BagInfo]
    aerial_bags: list[BagInfo]
    colour: np.ndarray  # ns per position, -1 = unreadable
    depth: np.ndarray
    aerial: np.ndarray
    ground_odom: Odometry
    aerial_odom: Odometry
    K: np.ndarray | None
    size: tuple[int, int] | None  # ground (W, H) from camera_info
    aerial_size: tuple[int, int] | None
    unreadable_odom: int = 0


@dataclass
class FramePlan:
    index: int
    colour_pos: int
    depth_pos: int
    aerial_pos: int | None
    ground_ns: int
    depth_ns: int
    aerial_ns: int | None
    T_ground: np.ndarray
    T_aerial: np.ndarray | None
    label: Path | None = None


@dataclass
class SequenceSummary:
    """Frames kept and dropped, and why (pairing counts are known before writing; the rest after)."""

    name: str
    colour_images: int = 0
    strided_out: int = 0
    unreadable_stamp: int = 0
    no_depth: int = 0
    no_ground_pose: int = 0
    planned: int = 0
    no_aerial: int = 0
    no_aerial_pose: int = 0
    with_aerial: int = 0
    labelled: int = 0
    labels_unmatched: int = 0
    labels_on_dropped: int = 0
    # written
    written: int = 0
    already_done: int = 0
    corrupt_colour: int = 0
    corrupt_depth: int = 0
    size_mismatch: int = 0
    corrupt_aerial: int = 0
    aerial_written: int = 0
    depth_median_mm: float | None = None  # of the first written frame: a check that depth is in mm

    def pairing(self) -> dict:
        keys = ("colour_images", "strided_out", "unreadable_stamp", "no_depth", "no_ground_pose", "planned",
                "no_aerial", "no_aerial_pose", "with_aerial", "labelled", "labels_unmatched", "labels_on_dropped")
        return {k: getattr(self, k) for k in keys}


@dataclass
class ImportReport:
    out: Path
    sequences: list[SequenceSummary]
    skipped_sequences: dict[str, str]
    scan_s: float = 0.0
    write_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)  # summed seconds per worker stage

    @property
    def frames(self) -> int:
        return sum(s.written + s.already_done for s in self.sequences)


def _span(ns: np.ndarray) -> str:
    ns = np.asarray(ns)
    ns = ns[ns >= 0]
    if ns.size == 0:
        return "no stamps"
    return f"[{ns.min() / 1e9:.3f} s, {ns.max() / 1e9:.3f} s]"


# --------------------------------------------------------------------------- pass 1: scan


def _odometry(track: list[tuple[int, tuple, tuple]], frame_id: str, child: str) -> Odometry:
    if not track:
        return Odometry(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), frame_id, child)
    stamps = np.array([t for t, _, _ in track], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    keep = np.concatenate([[True], np.diff(stamps) > 0])  # a repeated stamp keeps its first sample
    pos = np.array([p for _, p, _ in track], dtype=np.float64)[order][keep]
    quat = np.array([q for _, _, q in track], dtype=np.float64)[order][keep]
    return Odometry(stamps[keep], pos, quat, frame_id, child)


def scan_sequence(name: str, folder: Path, ground_bags: list[BagInfo], aerial_bags: list[BagInfo],
                  topics: Topics, tick: Callable[[int], None]) -> SequenceScan:
    colour: list[int] = []
    depth: list[int] = []
    aerial: list[int] = []
    tracks: dict[str, list] = {topics.ground_odom: [], topics.aerial_odom: []}
    frames: dict[str, tuple[str, str]] = {}
    K = size = aerial_size = None
    unreadable_odom = 0
    n = 0

    def odom(topic: str, raw: bytes) -> None:
        nonlocal unreadable_odom
        try:
            stamp, frame_id, child, p, q = parse_odometry(raw)
        except CorruptImage:
            unreadable_odom += 1
            return
        if not all(math.isfinite(c) for c in (*p, *q)) or sum(c * c for c in q) < 1e-12:
            unreadable_odom += 1
            return
        tracks[topic].append((stamp, p, q))
        frames.setdefault(topic, (frame_id, child))

    ground_topics = [topics.ground_color, topics.ground_depth, topics.ground_info, topics.ground_odom]
    for topic, _, raw in iter_messages(ground_bags, ground_topics):
        if topic == topics.ground_color:
            colour.append(header_stamp_ns(raw))
        elif topic == topics.ground_depth:
            depth.append(header_stamp_ns(raw))
        elif topic == topics.ground_odom:
            odom(topic, raw)
        elif K is None:
            try:
                info = deserialize(raw, "sensor_msgs/msg/CameraInfo")
                k = np.asarray(info.K, dtype=np.float64).reshape(3, 3)
                if np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0:
                    K, size = k, (int(info.width), int(info.height))
            except CorruptImage:
                pass
        n += 1
        if n % 512 == 0:
            tick(512)
    for topic, _, raw in iter_messages(aerial_bags, [topics.aerial_color, topics.aerial_odom]):
        if topic == topics.aerial_color:
            aerial.append(header_stamp_ns(raw))
            if aerial_size is None:
                try:
                    img = decode_color(deserialize(raw, "sensor_msgs/msg/CompressedImage").data)
                    aerial_size = (img.shape[1], img.shape[0])
                except CorruptImage:
                    pass
        else:
            odom(topic, raw)
        n += 1
        if n % 512 == 0:
            tick(512)
    tick(n % 512)
    gf = frames.get(topics.ground_odom, ("", ""))
    af = frames.get(topics.aerial_odom, ("", ""))
    return SequenceScan(
        name, folder, ground_bags, aerial_bags,
        np.array(colour, dtype=np.int64), np.array(depth, dtype=np.int64), np.array(aerial, dtype=np.int64),
        _odometry(tracks[topics.ground_odom], *gf), _odometry(tracks[topics.aerial_odom], *af),
        K, size, aerial_size, unreadable_odom,
    )


# --------------------------------------------------------------------------- pass 2: plan


def _no_overlap(a_ns: np.ndarray, b_ns: np.ndarray, slack_ns: float) -> bool:
    return a_ns.max() < b_ns.min() - slack_ns or a_ns.min() > b_ns.max() + slack_ns


def plan_sequence(scan: SequenceScan, opts: ImportOptions, topics: Topics) -> tuple[list[FramePlan], SequenceSummary]:
    """The frames to write, and the pairing summary. DataError when nothing can pair."""
    s = SequenceSummary(scan.name, colour_images=int(scan.colour.size))
    where = scan.folder
    for what, arr, topic in (("ground colour", scan.colour, topics.ground_color),
                             ("ground depth", scan.depth, topics.ground_depth),
                             ("aerial colour", scan.aerial, topics.aerial_color)):
        if not np.any(arr >= 0):
            raise DataError(where, f"no readable {what} message on {topic}")
    for what, o, topic in (("ground", scan.ground_odom, topics.ground_odom), ("aerial", scan.aerial_odom, topics.aerial_odom)):
        if o.stamps_ns.size == 0:
            raise DataError(where, f"no readable {what} odometry on {topic}")
    if scan.K is None:
        raise DataError(where, f"no usable camera_info on {topics.ground_info}")
    max_dt_ns = opts.max_dt * 1e9
    positions = np.arange(scan.colour.size)
    strided = positions % opts.stride == 0
    s.strided_out = int((~strided).sum())
    readable = strided & (scan.colour >= 0)
    s.unreadable_stamp = int((strided & (scan.colour < 0)).sum())
    cand = positions[readable]
    c_ns = scan.colour[cand]
    origin = int(c_ns.min())  # pairing on offsets from here keeps float64 at ns precision

    def sec(ns: np.ndarray) -> np.ndarray:
        return (np.asarray(ns, dtype=np.int64) - origin) / 1e9

    d_pos = np.flatnonzero(scan.depth >= 0)
    d_ns = scan.depth[d_pos]
    if _no_overlap(c_ns, d_ns, max_dt_ns):
        raise DataError(where, f"ground colour {_span(c_ns)} and depth {_span(d_ns)} do not overlap in time")
    pd = pair_by_stamp(sec(c_ns), sec(d_ns), opts.max_dt)
    s.no_depth = len(pd.unmatched_a)
    if not pd.pairs:
        raise DataError(where, f"no ground colour image has a depth image within --max-dt {opts.max_dt:g} s")
    g_i = np.array([i for i, _ in pd.pairs])
    g_pos, g_ns = cand[g_i], c_ns[g_i]
    g_dpos = d_pos[[j for _, j in pd.pairs]]
    T_odom, ok = scan.ground_odom.poses(g_ns)
    s.no_ground_pose = int((~ok).sum())
    if not ok.any():
        raise DataError(where, f"ground odometry {scan.ground_odom.span()} does not cover the ground images {_span(g_ns)}"
                               f" (gaps over {MAX_POSE_GAP_S} s are not bridged)")
    g_pos, g_ns, g_dpos, T_ground = g_pos[ok], g_ns[ok], g_dpos[ok], T_odom[ok] @ opts.T_body_cam_ground

    a_pos = np.flatnonzero(scan.aerial >= 0)
    a_ns = scan.aerial[a_pos]
    offset_ns = opts.aerial_clock_offset * 1e9
    if _no_overlap(g_ns, a_ns - offset_ns, max_dt_ns):
        raise DataError(where, f"ground images {_span(g_ns)} and aerial images {_span(a_ns)} do not overlap in time"
                               f" (aerial clock offset {opts.aerial_clock_offset:g} s; set --aerial-clock-offset if the"
                               " clocks differ)")
    pa = pair_by_stamp(sec(g_ns), sec(a_ns), opts.max_dt, offset=opts.aerial_clock_offset)
    if not pa.pairs:
        raise DataError(where, f"no ground image has an aerial image within --max-dt {opts.max_dt:g} s"
                               f" (aerial clock offset {opts.aerial_clock_offset:g} s)")
    partner = dict(pa.pairs)
    paired_a_ns = np.array([a_ns[j] for _, j in pa.pairs], dtype=np.int64)
    T_aodom, a_ok = scan.aerial_odom.poses(paired_a_ns)
    T_world_aodom = opts.T_world_aerial_odom if opts.T_world_aerial_odom is not None else np.eye(4)
    aerial_pose = {}
    for (i, j), T, good in zip(pa.pairs, T_aodom, a_ok):
        if good:
            aerial_pose[i] = (j, T_world_aodom @ T @ opts.T_body_cam_aerial)
    s.no_aerial = len(g_pos) - len(partner)
    s.no_aerial_pose = len(partner) - len(aerial_pose)
    s.with_aerial = len(aerial_pose)
    if not aerial_pose:
        raise DataError(where, f"aerial odometry {scan.aerial_odom.span()} covers none of the paired aerial images"
                               f" {_span(paired_a_ns)}")
    plans = []
    for i in range(len(g_pos)):
        j_T = aerial_pose.get(i)
        plans.append(FramePlan(
            index=int(g_pos[i]), colour_pos=int(g_pos[i]), depth_pos=int(g_dpos[i]),
            aerial_pos=int(a_pos[j_T[0]]) if j_T else None,
            ground_ns=int(g_ns[i]), depth_ns=int(scan.depth[g_dpos[i]]),
            aerial_ns=int(a_ns[j_T[0]]) if j_T else None,
            T_ground=T_ground[i], T_aerial=j_T[1] if j_T else None,
        ))
    s.planned = len(plans)
    return plans, s


def attach_labels(plans: list[FramePlan], scan: SequenceScan, folder: Path | None, s: SequenceSummary) -> None:
    if folder is None:
        return
    positions = np.flatnonzero(scan.colour >= 0)
    found = match_labels(folder, scan.colour[positions], positions)
    s.labels_unmatched = len(found.unmatched)
    planned = {p.index: p for p in plans}
    for index, path in found.by_index.items():
        if index in planned:
            planned[index].label = path
            s.labelled += 1
        else:
            s.labels_on_dropped += 1


# --------------------------------------------------------------------------- pass 3: write


@dataclass
class FrameJob:
    """What a worker needs for one frame: its file stem, its label file, and the raw messages."""

    index: int
    label: Path | None
    colour_raw: bytes
    depth_raw: bytes
    aerial_raw: bytes | None


@dataclass
class FrameOutcome:
    dropped: str | None = None  # why the frame was not written
    aerial_dropped: str | None = None
    error: tuple[str, str] | None = None  # a DataError (path, message), re-raised by the main process
    timings: dict[str, float] = field(default_factory=dict)


class _Inline:
    """Executor stand-in that runs each job at submit time (``workers=0``)."""

    def submit(self, fn, *args) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # handed to the caller through the future, as a pool would
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        return None


def write_file_atomic(path: Path, data: bytes | memoryview) -> None:
    """``data`` to ``path`` through a temporary sibling and a rename, as
    :func:`caml_seg.data.format.write_bytes_atomic` does (same temporary name, so a rerun's
    DatasetWriter removes leftovers), with one open, write, close and rename: the folder must exist."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    os.close(fd)
    os.replace(tmp, path)


class _SequenceWriter:
    """Turns FrameJobs into image files (in worker processes) and frames.jsonl lines (in order).

    Holds only plain, picklable settings, so that a worker process can have one."""

    def __init__(self, root: Path, seq: str, ground: str, aerial: str, K_ground: np.ndarray,
                 size: tuple[int, int], K_aerial: np.ndarray, aerial_size: tuple[int, int],
                 num_classes: int, encoder: str):
        self.root, self.seq, self.ground, self.aerial = Path(root), seq, ground, aerial
        self.K_ground, self.size, self.K_aerial, self.aerial_size = K_ground, size, K_aerial, aerial_size
        self.num_classes, self.encoder = num_classes, encoder

    def make_folders(self, labels: bool) -> None:
        kinds = [(self.ground, "rgb"), (self.ground, "depth"), (self.aerial, "rgb")] + [(self.ground, "label")] * labels
        for agent, kind in kinds:
            image_path(self.root, self.seq, agent, kind, "x").parent.mkdir(parents=True, exist_ok=True)

    def process(self, job: FrameJob) -> FrameOutcome:
        try:
            return self._process(job)
        except DataError as exc:  # a bad label file: bad input, reported by the main process
            return FrameOutcome(error=(str(exc.path), exc.message))

    def _process(self, job: FrameJob) -> FrameOutcome:
        out = FrameOutcome()
        tm = out.timings
        t0 = time.perf_counter()
        file = f"{job.index:06d}"
        try:
            colour = decode_color(deserialize(job.colour_raw, "sensor_msgs/msg/CompressedImage").data)
        except CorruptImage as exc:
            out.dropped = f"corrupt_colour:{exc}"
            return out
        try:
            dmsg = deserialize(job.depth_raw, "sensor_msgs/msg/CompressedImage")
            depth, dw, dh = depth_png(dmsg.format, dmsg.data)  # the message's PNG itself, checked
        except CorruptImage as exc:
            out.dropped = f"corrupt_depth:{exc}"
            return out
        if (colour.shape[1], colour.shape[0]) != self.size or (dw, dh) != self.size:
            out.dropped = (f"size_mismatch:colour {colour.shape[1]}x{colour.shape[0]}, depth {dw}x{dh}, "
                           f"camera_info {self.size[0]}x{self.size[1]}")
            return out
        aerial = None
        if job.aerial_raw is not None:
            try:
                aerial = decode_color(deserialize(job.aerial_raw, "sensor_msgs/msg/CompressedImage").data)
                if (aerial.shape[1], aerial.shape[0]) != self.aerial_size:
                    raise CorruptImage(f"size {aerial.shape[1]}x{aerial.shape[0]} differs from the sequence's"
                                       f" {self.aerial_size[0]}x{self.aerial_size[1]}")
            except CorruptImage as exc:
                out.aerial_dropped = str(exc)
                aerial = None
        label = None
        if job.label is not None:
            label = self._label(job.label)
        t1 = time.perf_counter()
        rgb_png = encode_rgb_png(colour, self.encoder)
        aerial_png = encode_rgb_png(aerial, self.encoder) if aerial is not None else None
        t2 = time.perf_counter()
        g, a = self.ground, self.aerial
        write_file_atomic(image_path(self.root, self.seq, g, "rgb", file), rgb_png)
        write_file_atomic(image_path(self.root, self.seq, g, "depth", file), depth)
        if label is not None:
            write_file_atomic(image_path(self.root, self.seq, g, "label", file), label)
        if aerial_png is not None:
            write_file_atomic(image_path(self.root, self.seq, a, "rgb", file), aerial_png)
        t3 = time.perf_counter()
        tm.update(decode=t1 - t0, encode=t2 - t1, write=t3 - t2)
        return out

    def _label(self, path: Path) -> bytes:
        img = read_png(path, "label")  # DataError naming the file: bad labels are bad input
        if (img.shape[1], img.shape[0]) != self.size:
            raise DataError(path, f"label is {img.shape[1]}x{img.shape[0]}, the ground images {self.size[0]}x{self.size[1]}")
        bad = np.unique(img[(img >= self.num_classes) & (img != IGNORE_INDEX)])
        if bad.size:
            raise DataError(path, f"label ids {bad.tolist()} are outside the class map (0..{self.num_classes - 1}, 255 = ignore)")
        return path.read_bytes()

    def line(self, plan: FramePlan, outcome: FrameOutcome) -> dict:
        file = f"{plan.index:06d}"
        agents = {self.ground: {"stamp": plan.ground_ns / 1e9, "file": file, "K": self.K_ground,
                                "T_world_cam": plan.T_ground, "depth_stamp": plan.depth_ns / 1e9}}
        if plan.aerial_ns is not None and outcome.aerial_dropped is None:
            agents[self.aerial] = {"stamp": plan.aerial_ns / 1e9, "file": file, "K": self.K_aerial,
                                   "T_world_cam": plan.T_aerial}
        return agents


class _Done:
    """A finished job, as a Future would hand it over."""

    def __init__(self, outcome: FrameOutcome):
        self.outcome = outcome

    def result(self) -> FrameOutcome:
        return self.outcome


#: bytes of shared memory per frame in flight (a frame's raw messages; a larger one goes through the pipe).
SLOT_BYTES = 4 << 20


class _ForkPool:
    """Worker processes, forked from this one, that run :meth:`_SequenceWriter.process` on the frames.

    Processes rather than threads: fpng holds the GIL while it encodes, and so does much of the
    per-frame Python, so two threads mostly take turns. The raw messages go to a worker through
    memory shared with it (one copy in, none out: the depth PNG is written straight from there); a
    pipe per worker carries a 40-byte job header one way and the small pickled outcome the other.
    Job ``k`` goes to worker ``k mod N`` and sits in slot ``k mod slots``; the caller takes the results
    in job order and keeps fewer than ``slots`` jobs in flight, so a slot is free again by the time it
    comes round. A job larger than a slot travels through the pipe instead."""

    HEADER = struct.Struct("<qiiqqq")  # index, slot (-1: payload follows), label bytes, colour, depth, aerial (-1: none)
    LENGTH = struct.Struct("<I")

    def __init__(self, workers: int, sw: _SequenceWriter, slots: int, slot_bytes: int | None = None):
        import mmap
        import multiprocessing

        slot_bytes = slot_bytes or SLOT_BYTES
        self.slots, self.slot_bytes = slots, slot_bytes
        self.shm = mmap.mmap(-1, slots * slot_bytes)  # MAP_SHARED | MAP_ANONYMOUS: shared with the children
        self.sent = self.received = 0
        pipes = [(os.pipe(), os.pipe()) for _ in range(workers)]
        every = [fd for (a, b), (c, d) in pipes for fd in (a, b, c, d)]
        ctx = multiprocessing.get_context("fork")
        self.procs, self.job_w, self.result_r = [], [], []
        try:
            for (job_r, _job_w), (_res_r, res_w) in pipes:
                others = [fd for fd in every if fd not in (job_r, res_w)]
                proc = ctx.Process(target=_fork_worker, args=(sw, self.shm, slot_bytes, job_r, res_w, others),
                                   name="import-coped worker", daemon=True)
                proc.start()
                self.procs.append(proc)
        finally:
            for (job_r, job_w), (res_r, res_w) in pipes:
                os.close(job_r)
                os.close(res_w)
                self.job_w.append(job_w)
                self.result_r.append(res_r)

    def submit(self, fn, job: FrameJob) -> _Done | _Pending:  # ``fn`` is sw.process, run by the worker
        k = self.sent
        parts = [job.colour_raw, job.depth_raw] + ([job.aerial_raw] if job.aerial_raw is not None else [])
        size = sum(len(x) for x in parts)
        label = os.fsencode(job.label) if job.label is not None else b""
        slot = k % self.slots if size <= self.slot_bytes else -1
        header = self.HEADER.pack(job.index, slot, len(label), len(job.colour_raw), len(job.depth_raw),
                                  len(job.aerial_raw) if job.aerial_raw is not None else -1)
        if slot >= 0:
            pos = slot * self.slot_bytes
            for x in parts:
                self.shm[pos : pos + len(x)] = x
                pos += len(x)
            _write_all(self.job_w[k % len(self.procs)], [header, label])
        else:
            _write_all(self.job_w[k % len(self.procs)], [header, label, *parts])
        self.sent += 1
        return _Pending(self, k)

    def result(self, k: int) -> FrameOutcome:
        if k != self.received:
            raise RuntimeError(f"results are taken in job order: asked for {k}, next is {self.received}")
        w = k % len(self.procs)
        head = _read_exact(self.result_r[w], self.LENGTH.size)
        if len(head) < self.LENGTH.size:
            self.procs[w].join(timeout=5)
            raise RuntimeError(f"import worker {w} died (exit code {self.procs[w].exitcode})")
        msg = pickle.loads(_read_exact(self.result_r[w], self.LENGTH.unpack(head)[0]))
        self.received += 1
        if isinstance(msg, str):  # a bug in the worker: its traceback
            raise RuntimeError(f"import worker {w} failed:\n{msg}")
        return msg

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Workers see the end of their job pipe, finish the job at hand and exit."""
        for fd in self.job_w:
            os.close(fd)
        self.job_w = []
        for proc in self.procs:
            proc.join(timeout=30)
            if proc.is_alive():
                proc.terminate()
                proc.join()
        for fd in self.result_r:
            os.close(fd)
        self.result_r = []
        self.shm.close()


class _Pending:
    def __init__(self, pool: _ForkPool, k: int):
        self.pool, self.k = pool, k

    def result(self) -> FrameOutcome:
        return self.pool.result(self.k)


def _write_all(fd: int, parts: list) -> None:
    views = [memoryview(x).cast("B") for x in parts if len(x)]
    while views:
        n = os.writev(fd, views)
        while views and n >= len(views[0]):
            n -= len(views[0])
            views.pop(0)
        if n:
            views[0] = views[0][n:]


def _read_exact(fd: int, n: int) -> bytes:
    """``n`` bytes, or fewer at the end of the pipe."""
    chunks, got = [], 0
    while got < n:
        chunk = os.read(fd, n - got)
        if not chunk:
            break
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _keep_freed_memory() -> None:
    """Have glibc's malloc keep the memory a frame frees for the next frame. By default it hands the
    decoded images (0.9 MB each) and encoder buffers back to the kernel after each frame and takes
    fresh zeroed pages for the next one: page faults that cost about as much as one JPEG decode per
    frame. The worker's heap stays at its per-frame peak (a few MB) instead. No-op off glibc."""
    import ctypes
    import ctypes.util

    if os.environ.get("CAML_COPED_MALLOC") == "default":
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_MMAP_THRESHOLD, 32 << 20)  # blocks up to 32 MB come from the heap, not their own mmap
    mallopt(M_TRIM_THRESHOLD, 256 << 20)  # and the heap is not trimmed below 256 MB of free space


def _fork_worker(sw: _SequenceWriter, shm, slot_bytes: int, job_r: int, res_w: int, others: list[int]) -> None:
    import signal
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C and closes the pipes
    _keep_freed_memory()
    for fd in others:  # other workers' pipe ends: without them a worker sees EOF when the parent goes
        os.close(fd)
    view = memoryview(shm)
    head_size = _ForkPool.HEADER.size
    while True:
        head = _read_exact(job_r, head_size)
        if len(head) < head_size:
            break
        index, slot, n_label, nc, nd, na = _ForkPool.HEADER.unpack(head)
        try:
            label = Path(os.fsdecode(_read_exact(job_r, n_label))) if n_label else None
            if slot >= 0:
                pos = slot * slot_bytes
                colour, depth = view[pos : pos + nc], view[pos + nc : pos + nc + nd]
                aerial = view[pos + nc + nd : pos + nc + nd + na] if na >= 0 else None
            else:
                colour, depth = _read_exact(job_r, nc), _read_exact(job_r, nd)
                aerial = _read_exact(job_r, na) if na >= 0 else None
            msg = sw.process(FrameJob(index, label, colour, depth, aerial))
            del colour, depth, aerial
        except Exception:
            msg = traceback.format_exc()
        body = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        _write_all(res_w, [_ForkPool.LENGTH.pack(len(body)), body])
    os.close(res_w)
    os.close(job_r)


def _pool(workers: int, sw: _SequenceWriter, slots: int):
    """Worker processes where the OS can fork (forked, a worker starts in milliseconds with the modules
    already imported); elsewhere threads."""
    import multiprocessing

    if "fork" in multiprocessing.get_all_start_methods():
        return _ForkPool(workers, sw, slots)
    return ThreadPoolExecutor(workers)


class _Fetcher:
    """Pulls the messages a plan needs from a stream, keeping only those (few) still to be used."""

    def __init__(self, stream: Iterator[tuple[str, int, bytes]], needed: set[tuple[str, int]], where: Path):
        self.stream, self.needed, self.where = stream, needed, where
        self.buffer: dict[tuple[str, int], bytes] = {}

    def get(self, topic: str, pos: int) -> bytes:
        key = (topic, pos)
        while key not in self.buffer:
            try:
                t, p, raw = next(self.stream)
            except StopIteration:
                raise DataError(self.where, f"message {pos} of {topic} vanished between passes (bags changed?)") from None
            if (t, p) in self.needed:
                self.buffer[(t, p)] = raw
        self.needed.discard(key)
        return self.buffer.pop(key)


def import_coped(opts: ImportOptions, log: Callable[[str], None] = print) -> ImportReport:
    """Import every sequence under ``opts.bags`` that has both robots into ``opts.out``."""
    from tqdm import tqdm

    if opts.ground == opts.aerial:
        raise UsageError(f"--ground and --aerial are both '{opts.ground}'")
    if not opts.max_dt >= 0:
        raise UsageError(f"--max-dt must be non-negative, got {opts.max_dt}")
    if opts.stride < 1:
        raise UsageError(f"--stride must be at least 1, got {opts.stride}")
    if opts.png_encoder not in PNG_ENCODERS:
        raise UsageError(f"PNG encoder {opts.png_encoder!r} is not available here; available: {list(PNG_ENCODERS)}")
    topics = Topics.coped(opts.ground, opts.aerial, **opts.topics)
    names = topics.as_dict()
    for key, topic in names.items():
        twins = [k for k, t in names.items() if t == topic and k != key]
        if twins:
            raise UsageError(f"{key.replace('_', ' ')} and {twins[0].replace('_', ' ')} are the same topic {topic}")
    bags_dir = Path(opts.bags)
    t_start = time.perf_counter()
    bags = find_bags(bags_dir)
    _check_robots(bags_dir, bags, opts)
    sequences = group_sequences(bags_dir, bags)
    skipped: dict[str, str] = {}
    chosen: dict[str, tuple[list[BagInfo], list[BagInfo]]] = {}
    for name, infos in sequences.items():
        g = sorted((b for b in infos if opts.ground in b.robots), key=lambda b: (b.start_ns, str(b.path)))
        a = sorted((b for b in infos if opts.aerial in b.robots), key=lambda b: (b.start_ns, str(b.path)))
        if g and a:
            chosen[name] = (g, a)
        else:
            robots = sorted(set().union(*(b.robots for b in infos)))
            skipped[name] = f"has robots {robots}, not both '{opts.ground}' and '{opts.aerial}'"
    if not chosen:
        listing = "; ".join(f"{n}: {r}" for n, r in skipped.items())
        raise DataError(bags_dir, f"no sequence has bags of both '{opts.ground}' and '{opts.aerial}' ({listing})")
    for name, why in skipped.items():
        log(f"skipping sequence {name}: it {why}")

    # pass 1: scan
    ground_keys = {"ground_color": topics.ground_color, "ground_info": topics.ground_info,
                   "ground_depth": topics.ground_depth, "ground_odom": topics.ground_odom}
    aerial_keys = {"aerial_color": topics.aerial_color, "aerial_odom": topics.aerial_odom}
    total = 0
    for g, a in chosen.values():
        folder = g[0].path.parent
        check_topics(g, opts.ground, ground_keys, folder)
        check_topics(a, opts.aerial, aerial_keys, folder)
        total += sum(b.counts.get(t, 0) for b in g for t in ground_keys.values())
        total += sum(b.counts.get(t, 0) for b in a for t in aerial_keys.values())
    scans: dict[str, SequenceScan] = {}
    with tqdm(total=total, desc="scanning bags", unit="msg", disable=not opts.progress, file=sys.stderr) as bar:
        for name, (g, a) in chosen.items():
            scans[name] = scan_sequence(name, g[0].path.parent, g, a, topics, bar.update)

    # plan
    classes = UNLABELED_CLASSES
    class_map = None
    if opts.labels is not None and not Path(opts.labels).is_dir():
        raise DataError(opts.labels, "labels folder does not exist")
    if opts.classes is not None:
        class_map = Path(opts.classes)
    elif opts.labels is not None:
        class_map = find_class_map(Path(opts.labels))
    if class_map is not None:
        classes = load_class_map(class_map)
    plans: dict[str, list[FramePlan]] = {}
    summaries: dict[str, SequenceSummary] = {}
    intrinsics: dict[str, dict] = {}
    for name, scan in scans.items():
        plans[name], summaries[name] = plan_sequence(scan, opts, topics)
        if opts.labels is not None:
            attach_labels(plans[name], scan, label_folder(Path(opts.labels), name, len(scans) == 1), summaries[name])
        intrinsics[name] = _aerial_intrinsics(scan, opts)
    scan_s = time.perf_counter() - t_start

    writer = DatasetWriter(
        opts.out,
        name=opts.name or Path(opts.out).resolve().name,
        source="coped",
        classes=classes,
        agents=[{"name": opts.ground, "role": "ground", "modalities": ["rgb", "depth"]},
                {"name": opts.aerial, "role": "aerial", "modalities": ["rgb"]}],
        ego=opts.ground,
        sequences=list(scans),
        meta=_meta(opts, topics, bags_dir, scans, summaries, intrinsics, class_map),
    )
    report = ImportReport(Path(opts.out), list(summaries.values()), skipped, scan_s=scan_s)
    t_write = time.perf_counter()
    for name, scan in scans.items():
        _write_sequence(writer, scan, plans[name], summaries[name], intrinsics[name], len(classes), topics, opts, report)
    report.write_s = time.perf_counter() - t_write
    return report


def _check_robots(bags_dir: Path, bags: list[BagInfo], opts: ImportOptions) -> None:
    seen: dict[str, list[str]] = {}
    for b in bags:
        for r in b.robots:
            seen.setdefault(r, []).append(str(b.path.relative_to(bags_dir)))
    for role, robot in (("ground", opts.ground), ("aerial", opts.aerial)):
        if robot not in seen:
            listing = "\n  ".join(f"{r}: {', '.join(p)}" for r, p in sorted(seen.items())) or "(none: no bag has robot-prefixed topics)"
            raise DataError(bags_dir, f"no bag has topics of the {role} robot '{robot}' (/{robot}/...). "
                                      f"Robots found, by their topics:\n  {listing}")


def _aerial_intrinsics(scan: SequenceScan, opts: ImportOptions) -> dict:
    if scan.aerial_size is None:
        raise DataError(scan.folder, "no aerial colour image decodes, so its size (and intrinsics) are unknown")
    w, h = scan.aerial_size
    if opts.aerial_intrinsics is not None:
        k, source = load_intrinsics(opts.aerial_intrinsics, w, h)
    else:
        k, source = d435_default(w, h), D435_SOURCE
    return {"source": source, "size": [w, h], "K": k.tolist()}


def _meta(opts, topics, bags_dir, scans, summaries, intrinsics, class_map) -> dict:
    aligned = opts.T_world_aerial_odom is not None
    first = next(iter(scans.values()))
    return {"coped": {
        "robots": {"ground": opts.ground, "aerial": opts.aerial},
        "topics": topics.as_dict(),
        "max_dt": opts.max_dt,
        "stride": opts.stride,
        "aerial_clock_offset": opts.aerial_clock_offset,
        "poses": {
            "T_world_cam": "T_world_odom · T_odom_body(t) · T_body_cam; odometry interpolated to the image "
                           f"stamp (lerp translation, slerp rotation, gaps over {MAX_POSE_GAP_S} s not bridged)",
            "world": f"the ground robot's odometry frame ('{first.ground_odom.frame_id}')",
            "aerial_odometry_frame": f"'{first.aerial_odom.frame_id}'",
            "aerial_aligned": aligned,
            "T_world_aerial_odom": (opts.T_world_aerial_odom if aligned else np.eye(4)).tolist(),
            "T_body_cam": {opts.ground: np.asarray(opts.T_body_cam_ground).tolist(),
                           opts.aerial: np.asarray(opts.T_body_cam_aerial).tolist()},
        },
        "ground_intrinsics": {n: {"source": f"camera_info {topics.ground_info}", "size": list(s.size), "K": s.K.tolist()}
                              for n, s in scans.items()},
        "aerial_intrinsics": intrinsics,
        "bags": {n: {"ground": [str(b.path.relative_to(bags_dir)) for b in s.ground_bags],
                     "aerial": [str(b.path.relative_to(bags_dir)) for b in s.aerial_bags]} for n, s in scans.items()},
        "pairing": {n: s.pairing() for n, s in summaries.items()},
        "labels": {"class_map": class_map.name if class_map else None, "given": opts.labels is not None},
    }}


def _write_sequence(writer: DatasetWriter, scan: SequenceScan, plans: list[FramePlan], s: SequenceSummary,
                    intrinsics: dict, num_classes: int, topics: Topics, opts: ImportOptions, report: ImportReport) -> None:
    from tqdm import tqdm

    done = writer.done_indices(scan.name)
    sw = _SequenceWriter(writer.root, scan.name, opts.ground, opts.aerial, scan.K, scan.size,
                         np.asarray(intrinsics["K"]), tuple(intrinsics["size"]), num_classes, opts.png_encoder)
    sw.make_folders(labels=any(p.label is not None for p in plans))
    g_needed = {(topics.ground_color, p.colour_pos) for p in plans} | {(topics.ground_depth, p.depth_pos) for p in plans}
    a_needed = {(topics.aerial_color, p.aerial_pos) for p in plans if p.aerial_pos is not None}
    g = _Fetcher(iter_messages(scan.ground_bags, [topics.ground_color, topics.ground_depth]), g_needed, scan.folder)
    a = _Fetcher(iter_messages(scan.aerial_bags, [topics.aerial_color]), a_needed, scan.folder)
    workers = max(0, int(opts.workers))
    pending: deque[tuple[FramePlan, Future]] = deque()
    timings = report.timings
    t_read = 0.0

    def finish(plan: FramePlan, fut: Future) -> None:
        outcome: FrameOutcome = fut.result()
        if outcome.error:
            raise DataError(*outcome.error)
        for k, v in outcome.timings.items():
            timings[k] = timings.get(k, 0.0) + v
        if outcome.dropped:
            kind = outcome.dropped.split(":", 1)[0]
            setattr(s, kind, getattr(s, kind) + 1)
            if getattr(s, kind) == 1:  # name the first of each kind; the summary counts the rest
                tqdm.write(f"{scan.name}: frame {plan.index} skipped: {outcome.dropped.split(':', 1)[1]}", file=sys.stderr)
        else:
            if outcome.aerial_dropped:
                s.corrupt_aerial += 1
                if s.corrupt_aerial == 1:
                    tqdm.write(f"{scan.name}: frame {plan.index} kept without {opts.aerial}: {outcome.aerial_dropped}",
                               file=sys.stderr)
            agents = sw.line(plan, outcome)
            s.aerial_written += opts.aerial in agents
            writer.write_frame(scan.name, plan.index, plan.ground_ns / 1e9, agents)
            s.written += 1
            if s.depth_median_mm is None:
                _check_depth_units(writer, scan.name, opts.ground, plan, s)
        bar.update(1)

    todo = sum(p.index not in done for p in plans)
    in_flight = 2 * max(workers, 1)
    pool = _pool(workers, sw, slots=in_flight + 1) if workers and todo else _Inline()
    try:
        with tqdm(total=len(plans), desc=f"importing {scan.name}", unit="frame", disable=not opts.progress,
                  file=sys.stderr) as bar:
            for plan in plans:
                t0 = time.perf_counter()
                colour_raw = g.get(topics.ground_color, plan.colour_pos)
                depth_raw = g.get(topics.ground_depth, plan.depth_pos)
                aerial_raw = a.get(topics.aerial_color, plan.aerial_pos) if plan.aerial_pos is not None else None
                t_read += time.perf_counter() - t0
                if plan.index in done:
                    s.already_done += 1
                    s.aerial_written += plan.aerial_pos is not None
                    bar.update(1)
                    continue
                job = FrameJob(plan.index, plan.label, colour_raw, depth_raw, aerial_raw)
                pending.append((plan, pool.submit(sw.process, job)))
                while len(pending) > in_flight:
                    finish(*pending.popleft())
            while pending:
                finish(*pending.popleft())
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # after an error: drop the frames not yet started
        g.stream.close()
        a.stream.close()
    timings["read"] = timings.get("read", 0.0) + t_read


#: medians of indoor/outdoor RealSense depth in millimetres fall well inside this range; outside it the
#: depth is probably in other units (CoPeD does not document them; mm is the RealSense default).
PLAUSIBLE_MEDIAN_MM = (150.0, 20_000.0)


def _check_depth_units(writer: DatasetWriter, seq: str, ground: str, plan: FramePlan, s: SequenceSummary) -> None:
    from tqdm import tqdm

    depth = read_png(image_path(writer.root, seq, ground, "depth", f"{plan.index:06d}"), "depth")
    valid = depth[depth > 0]
    s.depth_median_mm = float(np.median(valid)) if valid.size else 0.0
    lo, hi = PLAUSIBLE_MEDIAN_MM
    if not lo <= s.depth_median_mm <= hi:
        tqdm.write(f"{seq}: warning: median depth of frame {plan.index} is {s.depth_median_mm:g} (as mm); expected "
                   f"{lo:g}..{hi:g} mm — is the depth topic in millimetres?", file=sys.stderr)


def format_summary(report: ImportReport, max_dt: float, ground: str, aerial: str) -> str:
    lines = []
    for s in report.sequences:
        kept = s.written + s.already_done
        lines.append(f"{s.name}: {s.colour_images} {ground} colour images -> {kept} frames written"
                     + (f" ({s.already_done} already there)" if s.already_done else "")
                     + f", {s.aerial_written} with {aerial}")
        drops = [
            (s.strided_out, "left out by --stride"),
            (s.unreadable_stamp, "colour message unreadable"),
            (s.no_depth, f"no depth image within {max_dt:.4g} s"),
            (s.no_ground_pose, f"no {ground} odometry around the stamp"),
            (s.corrupt_colour, "corrupt colour image"),
            (s.corrupt_depth, "corrupt depth image"),
            (s.size_mismatch, "image sizes differ from camera_info"),
        ]
        for n, why in drops:
            if n:
                lines.append(f"  dropped {n:6d}: {why}")
        alone = [
            (s.no_aerial, f"no {aerial} image within {max_dt:.4g} s"),
            (s.no_aerial_pose, f"no {aerial} odometry around its stamp"),
            (s.corrupt_aerial, f"corrupt {aerial} image"),
        ]
        for n, why in alone:
            if n:
                lines.append(f"  {ground} alone {n:4d}: {why}")
        if s.labelled or s.labels_unmatched or s.labels_on_dropped:
            lines.append(f"  labelled {s.labelled}; label files matching no image: {s.labels_unmatched}; "
                         f"on dropped frames: {s.labels_on_dropped}")
    for name, why in report.skipped_sequences.items():
        lines.append(f"{name}: skipped, it {why}")
    return "\n".join(lines)


def summary_dict(report: ImportReport) -> dict:
    return {"sequences": [asdict(s) for s in report.sequences], "skipped_sequences": report.skipped_sequences,
            "frames": report.frames, "scan_s": report.scan_s, "write_s": report.write_s, "timings": report.timings}

"""Import benchmark: a ~1 GB pair of CoPeD-style bags at 640×480, imported by ``caml-seg import-coped``
in a child process; reported are paired frames per second, CPU per frame, and peak memory: of the
largest single process (``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss``) and of the import's whole
process tree (its worker processes included), sampled from /proc. Figures: docs/coped.md.

    python -m caml_seg.bench.coped [--gb 1.0] [--dir /tmp/coped-bench] [--workers N] [--json FILE] [--release]

``--release``: CoPeD as downloaded instead (``import-coped --release``): the bags without a depth
topic, a COCO-panoptic annotation of every colour image of both robots (segments of a few classes,
RGB-encoded ids) with their ``pred.json``, and an 8-bit MPEG-4 depth video per robot.

The bags are written with rosbags' Writer from a pool of distinct frames (textured colour as JPEG,
noisy planar depth as 16-bit PNG in compressedDepth form, sizes like a RealSense's), with CoPeD's
rates and unsynchronised clocks: colour 30 Hz with jitter, depth a few ms off with 1 % missing, the
aerial camera on its own phase with 2 % missing, odometry at 50 Hz (ground) and 30 Hz (aerial).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from caml_seg.coped.bags import CAMERA_INFO, COMPRESSED_IMAGE, ODOMETRY, Topics, typestore
from caml_seg.coped.images import COLOR_FORMAT, DEPTH_FORMAT, compressed_depth_payload
from caml_seg.data.io import AtomicPath, write_bytes_atomic, write_json_atomic

W, H = 640, 480
POOL = 24
K = np.array([[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]])


def _colour(rng: np.random.Generator, shade: int) -> bytes:
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    img = np.stack([x / W * 180 + shade, y / H * 160 + 40, (x + y) / (W + H) * 120 + 60], -1)
    for _ in range(30):
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        col = [int(v) for v in rng.integers(0, 256, 3)]
        if rng.random() < 0.5:
            cv2.circle(img, c, int(rng.integers(8, 60)), col, -1)
        else:
            cv2.rectangle(img, c, (c[0] + int(rng.integers(10, 120)), c[1] + int(rng.integers(10, 90))), col, -1)
    img += rng.normal(0, 3, img.shape).astype(np.float32)
    bgr = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def _depth(rng: np.random.Generator) -> bytes:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 1.5 + 2.5 * y / H + 0.8 * np.sin(x / 90.0) + rng.uniform(-0.3, 0.3)
    z *= 1 + rng.normal(0, 0.004, z.shape) * z  # RealSense-like noise growing with distance
    mm = np.rint(z * 1000).astype(np.uint16)
    mm[rng.random(mm.shape) < 0.03] = 0  # holes
    return cv2.imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1].tobytes()


def _header(t, ns: int, frame: str, seq: int):
    return t["std_msgs/msg/Header"](seq=seq, stamp=t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id=frame)


def _odom(t, ns: int, seq: int, x: float, y: float, yaw: float, frame: str):
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                                                   w=math.cos(yaw / 2)))
    v = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return t[ODOMETRY](header=_header(t, ns, frame, seq), child_frame_id="base_link",
                       pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                       twist=t["geometry_msgs/msg/TwistWithCovariance"](
                           twist=t["geometry_msgs/msg/Twist"](linear=v, angular=v), covariance=np.zeros(36)))


def write_bench_bags(out: Path, gigabytes: float, seed: int = 0, depth: bool = True,
                     folder: Path | None = None) -> tuple[list[Path], int]:
    """Write the ground and aerial bag of sequence BENCH under ``out`` (or in ``folder``), with or
    without the ground depth topic; returns (paths, colour frames)."""
    from rosbags.rosbag1 import Writer

    ts = typestore()
    t = ts.types
    rng = np.random.default_rng(seed)
    colours = [_colour(rng, 3 * i) for i in range(POOL)]
    depths = [_depth(rng) for _ in range(POOL)]
    per_frame = np.mean([len(c) for c in colours]) * 2 + np.mean([len(d) for d in depths]) * depth + 1500
    n = int(gigabytes * 1e9 / per_frame)
    topics = Topics.coped("wanda", "race1")
    data = folder or out / "BENCH" / "data"
    data.mkdir(parents=True, exist_ok=True)
    paths = [data / "BENCH_wanda_2023-05-19-15-37-54.bag", data / "BENCH_race1_2023_05_19_04_00_PM_1.bag"]
    for p in paths:
        p.unlink(missing_ok=True)
    t0 = 1_684_525_074_000_000_000
    period = 1e9 / 30
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    with Writer(paths[0]) as g, Writer(paths[1]) as a:
        gc = {k: g.add_connection(v, m, typestore=ts) for k, v, m in (
            ("c", topics.ground_color, COMPRESSED_IMAGE), ("i", topics.ground_info, CAMERA_INFO),
            ("d", topics.ground_depth, COMPRESSED_IMAGE), ("o", topics.ground_odom, ODOMETRY))}
        ac = {k: a.add_connection(v, m, typestore=ts) for k, v, m in (
            ("c", topics.aerial_color, COMPRESSED_IMAGE), ("o", topics.aerial_odom, ODOMETRY))}
        odom_g = odom_a = 0
        for k in range(n):
            ns = t0 + int(k * period + rng.uniform(-2e6, 2e6))
            frame = "wanda_forward_color_optical_frame"
            img = t[COMPRESSED_IMAGE](header=_header(t, ns, frame, k), format=COLOR_FORMAT,
                                      data=np.frombuffer(colours[k % POOL], np.uint8))
            g.write(gc["c"], ns, ts.serialize_ros1(img, COMPRESSED_IMAGE))
            info = t[CAMERA_INFO](header=_header(t, ns, frame, k), height=H, width=W, distortion_model="plumb_bob",
                                  D=np.zeros(5), K=K.ravel(), R=np.eye(3).ravel(), P=P.ravel(), binning_x=0,
                                  binning_y=0, roi=roi)
            g.write(gc["i"], ns, ts.serialize_ros1(info, CAMERA_INFO))
            if depth and rng.random() > 0.01:
                dns = ns + int(rng.uniform(-3e6, 3e6))
                dm = t[COMPRESSED_IMAGE](header=_header(t, dns, frame, k), format=DEPTH_FORMAT,
                                         data=np.frombuffer(compressed_depth_payload(depths[(k * 7) % POOL]), np.uint8))
                g.write(gc["d"], max(dns, ns), ts.serialize_ros1(dm, COMPRESSED_IMAGE))
            if rng.random() > 0.02:
                ans = ns + int(7e6 + rng.uniform(-3e6, 3e6))
                am = t[COMPRESSED_IMAGE](header=_header(t, ans, "race1_cam1", k), format=COLOR_FORMAT,
                                         data=np.frombuffer(colours[(k * 5 + 3) % POOL], np.uint8))
                a.write(ac["c"], ans, ts.serialize_ros1(am, COMPRESSED_IMAGE))
            while odom_g * 2e7 <= (k + 1) * period + 5e7:  # 50 Hz, running ahead of the images
                ons = t0 - int(5e7) + odom_g * int(2e7)
                s = (ons - t0) / 1e9
                g.write(gc["o"], ons, ts.serialize_ros1(_odom(t, ons, odom_g, 0.5 * s, 0.0, 0.1 * s, "wanda/odom"), ODOMETRY))
                odom_g += 1
            while odom_a * period <= (k + 1) * period + 5e7:  # 30 Hz
                ons = t0 - int(5e7) + int(odom_a * period)
                s = (ons - t0) / 1e9
                a.write(ac["o"], ons, ts.serialize_ros1(_odom(t, ons, odom_a, 0.0, 1.0 * s, 0.0, "map"), ODOMETRY))
                odom_a += 1
    return paths, n


def _panoptic_pool(rng: np.random.Generator) -> list[tuple[bytes, list[dict]]]:
    """Distinct COCO-panoptic annotations: a few class regions, each its own RGB-encoded segment id."""
    from caml_seg.coped.release_export import panoptic_png

    out = []
    for i in range(POOL):
        label = np.zeros((H, W), np.uint8)
        y0 = int(rng.integers(H // 3, 2 * H // 3))
        label[y0:] = 1  # floor
        for c in range(2, 8):
            x, y = int(rng.integers(0, W - 80)), int(rng.integers(0, y0))
            label[y:y + int(rng.integers(20, 120)), x:x + int(rng.integers(20, 160))] = c
        label[rng.random(label.shape) < 0.002] = 255
        out.append(panoptic_png(label, i))
    return out


def _depth_frame(rng: np.random.Generator) -> np.ndarray:
    """A monocular-depth-like video frame (BGR): 8-bit nearness of the benchmark's scene (a floor
    ramp and a wavy wall) with a few nearer boxes, as smooth as a network's estimate is. A depth
    network has no sensor speckle or holes, so the bags' noisy depth is not used here (docs/coped.md
    gives the import's figures with both)."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    z = 1.5 + 2.5 * y / H + 0.8 * np.sin(x / 90.0) + rng.uniform(-0.3, 0.3)
    for _ in range(4):  # objects: nearer, sharp-edged boxes, softened like a network's output
        x0, y0 = int(rng.integers(0, W - 120)), int(rng.integers(0, H - 120))
        z[y0:y0 + int(rng.integers(40, 120)), x0:x0 + int(rng.integers(40, 120))] *= rng.uniform(0.4, 0.8)
    near = np.clip(1.0 - z / 6.0, 0.0, 1.0)
    grey = cv2.GaussianBlur((near * 255).astype(np.uint8), (0, 0), 2.0)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def write_release(root: Path, gigabytes: float, seed: int = 0) -> tuple[list[Path], int]:
    """CoPeD's release layout of sequence BENCH under ``root``: the bags (no depth topic), both robots'
    annotations and depth videos. Returns (bag paths, colour frames)."""
    from rosbags.rosbag1 import Reader

    from caml_seg.coped.release import LABELS_DIR, SEQUENCES_DIR, VIDEO_DIR, stamp_name

    seq = root / SEQUENCES_DIR / "indoor" / "BENCH"
    paths, n = write_bench_bags(root, gigabytes, seed, depth=False, folder=seq)
    rng = np.random.default_rng(seed + 1)
    pool = _panoptic_pool(rng)
    greys = [_depth_frame(rng) for _ in range(8)]
    topics = Topics.coped("wanda", "race1")
    for path, robot, topic in ((paths[0], "wanda", topics.ground_color), (paths[1], "race1", topics.aerial_color)):
        with Reader(path) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            stamps = sorted(ts for _, ts, _ in reader.messages(connections=conns))  # record time = header stamp
        folder = root / LABELS_DIR / "BENCH" / robot
        (folder / "Annotations").mkdir(parents=True, exist_ok=True)
        anns = []
        for k, ns in enumerate(stamps):
            png, segments = pool[k % POOL]
            write_bytes_atomic(folder / "Annotations" / stamp_name(ns), png, make_parent=False)
            anns.append({"file_name": stamp_name(ns), "segments_info": segments})
        write_json_atomic(folder / "pred.json", {"annotations": anns})
        video = root / VIDEO_DIR / f"BENCH_{robot}_depth_n.mp4"
        with AtomicPath(video, keep_suffix=True) as tmp:
            writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (W, H))
            for k in range(len(stamps)):
                writer.write(greys[k % len(greys)])
            writer.release()
    return paths, n


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (Linux /proc)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except OSError:  # gone, or no /proc
            pass
    return out


def _rollup(pid: int) -> tuple[int, int]:
    """(RSS, PSS) of one process in KiB; (0, 0) once it is gone."""
    rss = pss = 0
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Rss:"):
                    rss = int(line.split()[1])
                elif line.startswith("Pss:"):
                    pss = int(line.split()[1])
    except OSError:
        pass
    return rss, pss


class TreeMemory(threading.Thread):
    """Samples the summed RSS and PSS of a process and its descendants every ``interval`` seconds and
    keeps the peaks (KiB). RSS counts pages that forked workers share with their parent once per
    process, so its sum is an upper bound; PSS splits shared pages between the processes."""

    def __init__(self, pid: int, interval: float = 0.1):
        super().__init__(daemon=True)
        self.pid, self.interval = pid, interval
        self.peak_rss = self.peak_pss = self.max_procs = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            procs = _tree(self.pid)
            mem = [_rollup(p) for p in procs]
            self.peak_rss = max(self.peak_rss, sum(r for r, _ in mem))
            self.peak_pss = max(self.peak_pss, sum(p for _, p in mem))
            self.max_procs = max(self.max_procs, sum(r > 0 for r, _ in mem))
            self.stop.wait(self.interval)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m caml_seg.bench.coped", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--gb", type=float, default=1.0, help="total size of the bag pair (default: 1.0)")
    p.add_argument("--dir", default="/tmp/coped-bench", help="work folder (bags, dataset)")
    p.add_argument("--workers", type=int, default=None, help="import-coped --workers (default: its own)")
    p.add_argument("--reuse", action="store_true", help="reuse bags already in --dir")
    p.add_argument("--json", help="write the figures here as JSON")
    p.add_argument("--release", action="store_true",
                   help="CoPeD as downloaded: labels of both robots and depth videos (import-coped --release)")
    args = p.parse_args(argv)
    work = Path(args.dir)
    bags_dir = work / ("release" if args.release else "bags")
    existing = sorted(bags_dir.rglob("*.bag")) if args.reuse else []
    t0 = time.perf_counter()
    if existing:
        paths, frames = existing, None
    else:
        shutil.rmtree(bags_dir, ignore_errors=True)
        paths, frames = write_release(bags_dir, args.gb) if args.release else write_bench_bags(bags_dir, args.gb)
    gen_s = time.perf_counter() - t0
    size = sum(q.stat().st_size for q in paths)
    print(f"bags: {size / 1e9:.3f} GB in {len(paths)} files ({gen_s:.1f} s to write)", file=sys.stderr)
    out = work / "dataset"
    shutil.rmtree(out, ignore_errors=True)
    summary = work / "summary.json"
    source = ["--release", str(bags_dir), "--sequence", "BENCH"] if args.release else ["--bags", str(bags_dir)]
    cmd = [sys.executable, "-m", "caml_seg", "import-coped", *source, "--ground", "wanda",
           "--aerial", "race1", "--out", str(out), "--json", str(summary)]
    if args.workers is not None:
        cmd += ["--workers", str(args.workers)]
    t1 = time.perf_counter()
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    sampler = TreeMemory(child.pid)
    sampler.start()
    stdout, _ = child.communicate()
    wall = time.perf_counter() - t1
    sampler.stop.set()
    sampler.join()
    if child.returncode != 0:
        print(stdout)
        return child.returncode
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)  # the import (and its workers, waited for by it)
    rss_mb = usage.ru_maxrss / 1024  # KiB on Linux: the largest single process
    cpu_s = usage.ru_utime + usage.ru_stime
    s = json.loads(summary.read_text())
    written = s["frames"]
    out_bytes = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    figures = {
        "bag_bytes": size,
        "colour_frames": frames,
        "frames_written": written,
        "with_aerial": sum(q["aerial_written"] for q in s["sequences"]),
        "peak_rss_mb": round(rss_mb, 1),
        "peak_tree_rss_mb": round(sampler.peak_rss / 1024, 1),
        "peak_tree_pss_mb": round(sampler.peak_pss / 1024, 1),
        "processes": sampler.max_procs,
        "wall_s": round(wall, 2),
        "scan_s": round(s["scan_s"], 2),
        "write_s": round(s["write_s"], 2),
        "frames_per_s_wall": round(written / wall, 1),
        "frames_per_s_import": round(written / (s["scan_s"] + s["write_s"]), 1),
        # load-independent: CPU seconds the import used (user + system), per frame
        "cpu_s": round(cpu_s, 2),
        "cpu_ms_per_frame": round(1000 * cpu_s / written, 2),
        "load_avg_1min_after": round(os.getloadavg()[0], 2),
        "worker_seconds": {k: round(v, 2) for k, v in s["timings"].items()},
        "release": bool(args.release),
        "dataset_bytes": out_bytes,
        "cpus": os.cpu_count(),
    }
    print(stdout, end="")
    print(json.dumps(figures, indent=1))
    if args.json:
        from caml_seg.data.format import write_json_atomic

        write_json_atomic(Path(args.json), figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`caml-seg predict/view --rerun serve` as a user sees it: the real command, the Rerun web viewer
it serves, in headless Chromium (software rendering), checked from outside.

- the page's viewer starts and streams from the command's gRPC server on localhost;
- once it has settled, every 2D view of the blueprint shows an image (it covers the view's middle
  and varies there), unlike an empty view ("No data available." on the background), and the 3D
  view shows points in the colours of the last frame served;
- the recording the viewer holds (its own ``save_recording``, read with rerun's reader) has every
  robot's images, both cameras, each model's prediction and error layer, one row per frame served (the first
  three of a sequence, by --max-frames);
- everything the command's process tree listens on is a loopback address.

Both pages share one browser. Needs Debian's ``chromium`` and ``playwright`` (the dev extra).
"""

from __future__ import annotations

import importlib.util
import ipaddress
import json
import os
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("viewer_screenshots", ROOT / "scripts" / "viewer_screenshots.py")
vs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vs)

# the software rasterizer draws every frame on the CPU: keep the page small (at 960×540 this test
# took 87 s of CPU, at 640×360 70 s, every 2D view's image still covering all of its box)
WIDTH, HEIGHT = 640, 360
TITLE_BAR = 24  # px of a view's title (or tab) bar at device scale 1
ALL_HIDDEN = dict.fromkeys(vs.PANELS, "hidden")  # the blueprint's views fill the page
SHOWN = 3  # frames served (--max-frames)


def _absent(reason: str):
    if os.environ.get("CI"):  # .ci/run installs both: a skip there would hide a broken install
        pytest.fail(f"{reason}, under CI")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser():
    try:
        import playwright.sync_api as pw_api
    except ImportError:
        _absent("playwright is not installed (pip install -e .[dev])")
    if vs.find_chromium() is None:
        _absent("no chromium browser found (apt-get install chromium, or set $CHROMIUM)")
    with pw_api.sync_playwright() as pw:
        b = vs.launch_browser(pw)
        yield b
        b.close()


@pytest.fixture(scope="module")
def caml_run(tiny_dataset, tmp_path_factory):
    """A real CAML run (teacher and student), one epoch each, on a small real encoder: the command
    is served by a fresh ``python -m caml_seg``, which cannot load the session's shared runs
    (conftest.py), trained on the test-only encoder=tiny; on ResNet-18 it would write 1.2 GB."""
    from caml_seg.cli import main

    out = tmp_path_factory.mktemp("viewer") / "caml"
    assert main(["train", "--variant", "caml", "--data", str(tiny_dataset), "--out", str(out), "epochs=1", "size=64",
                 "batch_size=4", "workers=0", "progress=false", "encoder=tu-lcnet_035"]) == 0
    return out


# --------------------------------------------------------------------------- the dataset on disk


def last_sequence(ds: Path) -> str:
    return json.loads((ds / "dataset.json").read_text())["sequences"][-1]


def frames_on_disk(ds: Path, seq: str) -> int:
    return len((ds / seq / "frames.jsonl").read_text().splitlines())


def shown_frame_colours(ds: Path, seq: str, index: int) -> np.ndarray:
    """Every RGB value of frame ``index`` of ``seq`` (both robots' images), quantized to 8 levels a channel."""
    last = json.loads((ds / seq / "frames.jsonl").read_text().splitlines()[index])
    pix = [np.asarray(Image.open(ds / seq / agent / "rgb" / f"{a['file']}.png").convert("RGB")).reshape(-1, 3)
           for agent, a in last["agents"].items()]
    return np.unique(np.concatenate(pix) // 32, axis=0)


# --------------------------------------------------------------------------- the screenshot


def view_cells(n_robots: int, n_models: int, w: int, h: int) -> tuple[list[tuple[str, tuple]], tuple]:
    """The blueprint's (caml_seg/viz/blueprint.py) cells in page pixels, all panels hidden:
    left 3/5: one row of 3 per robot, then a row of predictions and one of errors; right 2/5:
    the 3D tabs (3/5 of the height when the mIoU plot is below). ([(name, box)], 3D box)."""
    left_w = w * 3 / 5
    rows = [3] * n_robots + ([n_models, n_models] if n_models else [])
    cells = []
    for r, n in enumerate(rows):
        for c in range(n):
            cells.append((f"row {r} view {c}", (left_w * c / n, h * r / len(rows), left_w * (c + 1) / n,
                                                h * (r + 1) / len(rows))))
    scene = (left_w, 0, w, h * 3 / 5 if n_models else h)
    return cells, scene


def image_box(cell, aspect: float = 1.0, keep: float = 0.6):
    """The middle ``keep`` of where a view draws an image of ``aspect`` (w/h): fitted, centred
    below the title bar."""
    x0, y0, x1, y1 = cell
    y0 += TITLE_BAR
    cw, ch = x1 - x0, y1 - y0
    iw, ih = (ch * aspect, ch) if cw / ch > aspect else (cw, cw / aspect)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return tuple(int(round(v)) for v in (cx - keep * iw / 2, cy - keep * ih / 2, cx + keep * iw / 2,
                                         cy + keep * ih / 2))


def crop(img, box):
    x0, y0, x1, y1 = (int(v) for v in box)
    return img[y0:y1, x0:x1].reshape(-1, 3).astype(int)


def background(img) -> np.ndarray:
    """The viewer's background: the page's most common colour."""
    vals, counts = np.unique(img.reshape(-1, 3), axis=0, return_counts=True)
    return vals[counts.argmax()].astype(int)


def view_stats(img, n_robots, n_models, colours):
    """Per 2D view: (coverage, std); for the 3D view: (ink, data-coloured ink) fractions."""
    bg = background(img)
    cells, scene = view_cells(n_robots, n_models, img.shape[1], img.shape[0])
    stats = {}
    for name, cell in cells:
        px = crop(img, image_box(cell))
        stats[name] = (float((np.abs(px - bg).max(1) > 30).mean()), float(px.std(0).mean()))
    x0, y0, x1, y1 = scene
    px = crop(img, (x0 + 4, y0 + TITLE_BAR, x1 - 4, y1 - 4))
    ink = px[np.abs(px - bg).max(1) > 60]
    # a pixel is "data-coloured" when its 8-level quantization (or a neighbour's) is in the frame
    table = np.zeros((10, 10, 10), bool)
    for dr in range(3):
        for dg in range(3):
            for db in range(3):
                table[colours[:, 0] + dr, colours[:, 1] + dg, colours[:, 2] + db] = True
    q = ink // 32 + 1
    near = table[q[:, 0], q[:, 1], q[:, 2]]
    stats["3D"] = (len(ink) / len(px), float(near.mean()) if len(near) else 0.0)
    return stats


def looks_drawn(stats) -> bool:
    ok_2d = all(cov >= 0.6 and std >= 6 for name, (cov, std) in stats.items() if name != "3D")
    ink, coloured = stats["3D"]
    return ok_2d and ink >= 0.02 and coloured >= 0.5


# --------------------------------------------------------------------------- sockets


def _address(hex_ip: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    raw = bytes.fromhex(hex_ip)
    # the kernel prints each 32-bit word in host (little-endian) order
    raw = b"".join(struct.pack(">I", w) for w in struct.unpack(f"<{len(raw) // 4}I", raw))
    return ipaddress.ip_address(raw)


def listening_sockets(pids: set[int]) -> list[tuple[str, str, int]]:
    """(protocol, address, port) of the TCP listeners and unconnected UDP sockets that ``pids``
    hold, from the kernel's tables."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    found = []
    for table, listen_state in (("tcp", "0A"), ("tcp6", "0A"), ("udp", "07"), ("udp6", "07")):
        with open(f"/proc/net/{table}") as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                local, remote, state, inode = fields[1], fields[2], fields[3], fields[9]
                if inode in inodes and state == listen_state and (table.startswith("tcp") or
                                                                  int(remote.rsplit(":", 1)[1], 16) == 0):
                    ip, port = local.rsplit(":", 1)
                    found.append((table, str(_address(ip)), int(port, 16)))
    return found


def is_loopback(addr: str) -> bool:
    ip = ipaddress.ip_address(addr)
    return ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)


def test_loopback_address_decoding():
    assert _address("0100007F") == ipaddress.ip_address("127.0.0.1")
    assert _address("00000000") == ipaddress.ip_address("0.0.0.0")
    assert _address("00000000000000000000000001000000") == ipaddress.ip_address("::1")
    assert is_loopback(str(_address("0000000000000000FFFF00000100007F")))  # ::ffff:127.0.0.1
    with socket.socket() as s:  # a socket of this process, on every interface: found and not loopback
        s.bind(("0.0.0.0", 0))
        s.listen()
        port = s.getsockname()[1]
        assert ("tcp", "0.0.0.0", port) in listening_sockets({os.getpid()})
        assert not is_loopback("0.0.0.0")


# --------------------------------------------------------------------------- the test


def check_served(browser, args, ds: Path, models: list[str], tmp_path: Path, name: str) -> dict:
    t0 = time.monotonic()
    # one sequence, its first SHOWN frames: the viewer takes seconds a frame under the software
    # rasterizer, and three frames show everything eight did (a time series, the last frame's 3D points)
    seq = last_sequence(ds)
    frames = min(SHOWN, frames_on_disk(ds, seq))
    assert frames_on_disk(ds, seq) > frames  # --max-frames is what stops it
    served = vs.Served([*args, "--sequences", seq, "--max-frames", str(SHOWN)])

    def check_listeners():
        listeners = listening_sockets(vs.process_tree(served.proc.pid))
        assert {served.grpc_port, served.web_port} <= {port for _, _, port in listeners}, listeners
        assert all(is_loopback(addr) for _, addr, _ in listeners), f"listening beyond this machine: {listeners}"

    try:
        check_listeners()
        assert served.url.startswith(f"http://127.0.0.1:{served.web_port}/")

        assert served.frames == frames
        viewer = vs.Viewer(browser, served.url, width=WIDTH, height=HEIGHT, panels=ALL_HIDDEN)

        roles = [a["role"] for a in json.loads((ds / "dataset.json").read_text())["agents"]]
        expected = {f"{r}/{m}": frames for r in roles for m in ("rgb", "depth")}
        expected["ground/label"] = frames
        for m in models:
            expected[f"ground/pred/{m}"] = expected[f"ground/error/{m}"] = frames
            expected[f"metrics/miou/{m}"] = frames + 1  # one row a frame, and the static series style (colour, name)
        for r in roles:
            expected[f"world/{r}/camera"] = expected[f"world/{r}/camera/image"] = frames
            expected[f"world/{r}/points/rgb"] = frames
        # polled every 0.5 s (the viewer keeps drawing while the test waits: at 2 s the test took 32 s
        # and 48 s of the machine's CPU, at 0.5 s 25 s and 42 s)
        held = viewer.wait_for_rows(expected, interval=0.5)
        got = {k: held.get(k, 0) for k in expected}
        assert got == expected
        # it came from the command's gRPC server on this machine
        grpc = [(u, s) for u, s in viewer.responses if u.startswith(f"http://127.0.0.1:{served.grpc_port}/")]
        assert any("MessageProxyService/ReadMessages" in u and s == 200 for u, s in grpc), viewer.responses

        colours = shown_frame_colours(ds, seq, frames - 1)  # the 3D view holds the last frame shown
        stats = {}

        def ready(img):
            stats.update(view_stats(img, len(roles), len(models), colours))
            return looks_drawn(stats)

        try:
            img = viewer.settle(ready, timeout=240, interval=0.5)
        finally:
            Image.fromarray(viewer.screenshot()).save(tmp_path / f"{name}.png")  # kept when the test fails
        assert looks_drawn(stats), stats
        check_listeners()  # and still nothing else, with a viewer connected
        viewer.page.close()
        return {"stats": stats, "seconds": time.monotonic() - t0, "shape": img.shape}
    finally:
        tree = vs.process_tree(served.proc.pid)
        assert served.stop() == 0, "".join(served.output)
        # SIGTERM ends the wait and the rerun server with it: nothing of the command is left
        assert not any(Path(f"/proc/{p}").exists() for p in tree - {served.proc.pid}), tree


@pytest.mark.slow
def test_predict_and_view_in_a_real_browser(browser, tiny_dataset, caml_run, tmp_path):
    models = [caml_run.name, f"{caml_run.name}-teacher"]
    checked = {
        "predict": check_served(browser, ["predict", str(caml_run), str(caml_run / "teacher.pt"),
                                          "--data", str(tiny_dataset)], tiny_dataset, models, tmp_path, "predict"),
        "view": check_served(browser, ["view", str(tiny_dataset)], tiny_dataset, [], tmp_path, "view"),
    }
    for name, c in checked.items():
        print(f"{name}: settled in {c['seconds']:.0f} s; {c['stats']}")

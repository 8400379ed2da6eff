#!/usr/bin/env python3
"""Screenshots of the Rerun web viewer as a user sees it, for docs/viewer_view.png and
docs/viewer_predict.png; also the machinery tests/test_viewer_browser.py drives.

It runs the real commands, ``caml-seg view D --rerun serve`` and ``caml-seg predict RUN RUN
--data D --rerun serve``, opens the URL they print in headless Chromium (Debian's ``chromium``,
driven by the ``playwright`` package; no browser download), waits until the viewer has drawn the
recording, and saves the page. The viewer renders with Chromium's software rasterizer
(SwiftShader), so no GPU is needed.

    python scripts/viewer_screenshots.py                        # train two small models first
    python scripts/viewer_screenshots.py --runs runs/fcn runs/caml --data datasets/indoor-s1

Without ``--runs`` it trains FCN and CAML on the embedded default dataset for a few epochs
(``--epochs``) into ``--work``, and reuses them on later calls; give better runs to redraw the
pictures with them. Needs ``apt-get install chromium`` and ``pip install -e .[dev]`` (playwright).
"""

from __future__ import annotations

import argparse
import base64
import io
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Chromium's software WebGL/WebGPU path: the viewer runs without a GPU (and says "Software rasterizer")
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
# the viewer's side panels; "hidden" leaves the blueprint's views the whole page
PANELS = ("top", "blueprint", "selection", "time")


def find_chromium() -> str | None:
    """A Chromium binary: $CHROMIUM, else Debian's / Ubuntu's on the PATH."""
    if os.environ.get("CHROMIUM"):
        return os.environ["CHROMIUM"]
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_tree(pid: int) -> set[int]:
    """``pid`` and all its descendants, from /proc (Linux)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    tree, todo = set(), [pid]
    while todo:
        p = todo.pop()
        tree.add(p)
        todo.extend(children.get(p, []))
    return tree


class Served:
    """``caml-seg ARGS --rerun serve`` in a child process, serving until :meth:`stop`.

    ``url`` is the web-viewer URL the command printed; ``output`` its stdout and stderr so far.
    """

    URL_LINE = re.compile(r"rerun: web viewer at (\S+)")
    FRAMES_LINE = re.compile(r"^(\d+) frame\(s\) from \d+ sequence\(s\)")

    def __init__(self, args: list[str], *, grpc_port: int | None = None, web_port: int | None = None,
                 timeout: float = 300.0, env: dict | None = None):
        self.grpc_port, self.web_port = grpc_port or free_port(), web_port or free_port()
        self.argv = [sys.executable, "-m", "caml_seg", *args, "--rerun", "serve",
                     "--port", str(self.grpc_port), "--web-port", str(self.web_port), "--quiet"]
        self.output: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        threading.Thread(target=self._read, daemon=True).start()
        try:
            self.url = self._wait_for(self.URL_LINE, timeout).group(1)
            self.frames = int(self._wait_for(self.FRAMES_LINE, timeout).group(1))
            # every frame has reached the server; the command now serves until SIGTERM
            self._wait_for(re.compile(r"all frames sent"), timeout)
        except BaseException:
            self.stop()
            raise

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.output.append(line)
            self._lines.put(line)
        self._lines.put(None)

    def _wait_for(self, pattern: re.Pattern, timeout: float) -> re.Match:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{' '.join(self.argv)}: no line matching {pattern.pattern!r} within "
                                   f"{timeout:.0f} s; output:\n{''.join(self.output)}")
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise RuntimeError(f"{' '.join(self.argv)} exited ({self.proc.wait()}) before printing "
                                   f"{pattern.pattern!r}; output:\n{''.join(self.output)}")
            m = pattern.search(line)
            if m:
                return m

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM (the command's documented way to stop serving); its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:  # the rerun server too, which would outlive its parent
                for pid in process_tree(self.proc.pid):
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                self.proc.wait()
        return self.proc.returncode


def launch_browser(playwright, chromium: str | None = None):
    chromium = chromium or find_chromium()
    if chromium is None:
        raise RuntimeError("no chromium found (apt-get install chromium, or set $CHROMIUM)")
    return playwright.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)


class Viewer:
    """One browser page on a served viewer URL.

    Requests that leave this machine (fonts, the viewer's update check and analytics) are
    refused, so the page shows only what the command serves and needs no network.
    ``grpc_responses`` lists (url, status) of the page's calls to a gRPC port on localhost.
    """

    def __init__(self, browser, url: str, *, width: int = 1600, height: int = 900,
                 panels: dict[str, str] | None = None, start_timeout: float = 240.0):
        self.page = browser.new_page(viewport={"width": width, "height": height})
        self.responses: list[tuple[str, int]] = []
        self.page.route("**/*", self._only_local)
        self.page.on("response", lambda r: self.responses.append((r.url, r.status)))
        # no console listener: the viewer logs to the console all the time, and each message passed
        # to Python cost about 9 s of CPU a page (the browser test: 79 s of CPU with it, 61 without)
        # and its debug lines dropped in the page: the viewer logs its shader compiler at debug level
        # (about 20,000 lines in its first 20 s), each one serialized for the DevTools protocol that
        # drives the page; without them a page held its 3 frames after 8 s instead of 23 and cost
        # the browser 17 s of CPU instead of 45. Warnings and errors still reach the console.
        self.page.add_init_script("console.debug = () => {};")
        self.page.goto(url)
        # index.html sets window._handle once the WASM app has started
        self.page.wait_for_function("() => window._handle !== undefined", timeout=start_timeout * 1000,
                                    polling=500)
        if self.page.evaluate("() => window._handle.has_panicked()"):
            raise RuntimeError(f"the viewer crashed: {self.page.evaluate('() => window._handle.panic_message()')}")
        for panel, state in (panels or {}).items():
            self.page.evaluate("([p, s]) => window._handle.override_panel_state(p, s)", [panel, state])

    @staticmethod
    def _only_local(route):
        host = re.match(r"^[a-z+]+://([^/:]+|\[[^\]]+\])", route.request.url)
        if host and host.group(1) in ("127.0.0.1", "localhost", "[::1]"):
            route.continue_()
        else:
            route.abort()

    def screenshot(self):
        """The page as an RGB uint8 array (H, W, 3)."""
        import numpy as np
        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(self.page.screenshot())).convert("RGB"))

    def settle(self, ready=lambda img: True, timeout: float = 240.0, interval: float = 2.0):
        """Screenshots every ``interval`` s until ``ready(img)`` holds for two identical ones in a
        row (the viewer has drawn everything and stopped changing); that screenshot."""
        import numpy as np

        deadline, last = time.monotonic() + timeout, None
        while True:
            img = self.screenshot()
            if last is not None and np.array_equal(img, last) and ready(img):
                return img
            if self.page.evaluate("() => window._handle.has_panicked()"):
                raise RuntimeError(f"the viewer crashed: {self.page.evaluate('() => window._handle.panic_message()')}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the viewer did not settle within {timeout:.0f} s")
            last = img
            time.sleep(interval)

    def recording(self) -> bytes:
        """The recording the viewer holds, as .rrd bytes (the viewer's own ``save_recording``)."""
        b64 = self.page.evaluate("""() => {
            const u = window._handle.save_recording(); let s = '';
            for (let i = 0; i < u.length; i += 8192) s += String.fromCharCode.apply(null, u.subarray(i, i + 8192));
            return btoa(s); }""")
        return base64.b64decode(b64)

    def entity_rows(self) -> dict[str, int]:
        """Entity path (no leading /) → rows the viewer holds, read back with rerun's own reader."""
        import tempfile

        from rerun.chunk import RrdReader

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "viewer.rrd"
            path.write_bytes(self.recording())
            rows: dict[str, int] = {}
            for chunk in RrdReader(path).stream():
                key = chunk.entity_path.lstrip("/")
                rows[key] = rows.get(key, 0) + chunk.num_rows
        return rows

    def wait_for_rows(self, expected: dict[str, int], timeout: float = 240.0, interval: float = 2.0) -> dict[str, int]:
        """Polls the viewer's recording until each entity of ``expected`` has at least that many
        rows (every frame has arrived), or ``timeout``; what the viewer holds then."""
        from playwright.sync_api import Error

        deadline = time.monotonic() + timeout
        while True:
            try:
                held = self.entity_rows()
            except (Error, ValueError) as e:  # before the first data: no recording (store) yet
                if "No active recording" not in str(e) and "No recording store" not in str(e):
                    raise
                held = {}
            if all(held.get(k, 0) >= n for k, n in expected.items()) or time.monotonic() > deadline:
                return held
            time.sleep(interval)

    def save_png(self, path: Path, colours: int = 256) -> None:
        """The page as a palette PNG (about a third of the RGB file's size; the UI is flat colour)."""
        from PIL import Image

        img = Image.fromarray(self.screenshot()).quantize(colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        img.save(tmp, format="PNG", optimize=True)
        os.replace(tmp, path)


# --------------------------------------------------------------------------- the docs' pictures


def caml_seg(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "caml_seg", *args], check=True)


def train_runs(work: Path, epochs: int) -> list[Path]:
    runs = []
    for variant in ("fcn", "caml"):
        run = work / variant
        if (run / "student.pt").exists():
            pass  # trained on an earlier call: reused
        elif any(run.glob("*_last.pt")):  # interrupted: continue it
            caml_seg("train", "--out", str(run), "--resume", f"epochs={epochs}", "progress=false")
        else:
            caml_seg("train", "--variant", variant, "--out", str(run), f"epochs={epochs}", "progress=false")
        runs.append(run)
    return runs


def shoot(browser, args: list[str], out: Path, settle_s: float) -> None:
    served = Served(args)
    try:
        viewer = Viewer(browser, served.url, panels={"selection": "hidden"})
        held = viewer.wait_for_rows({"ground/rgb": served.frames, "aerial/rgb": served.frames}, timeout=settle_s)
        if held.get("ground/rgb", 0) < served.frames:
            raise TimeoutError(f"the viewer received {held.get('ground/rgb', 0)} of {served.frames} frames")
        viewer.settle(timeout=settle_s)
        viewer.save_png(out)
        print(f"wrote {out} ({out.stat().st_size // 1024} KiB)")
    finally:
        served.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", help="dataset to show (default: the embedded default dataset)")
    p.add_argument("--runs", nargs=2, metavar="RUN", help="two trained runs to compare (default: train FCN and CAML)")
    p.add_argument("--epochs", type=int, default=3, help="epochs of each stage when training (default 3)")
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "viewer-screenshots",
                   help="where the trained runs go (default runs/viewer-screenshots)")
    p.add_argument("--sequence", default=None,
                   help="sequence to show (default: the last, a validation sequence of the default split)")
    p.add_argument("--frames", type=int, default=20, help="frames to stream (default 20); the viewer shows the last")
    p.add_argument("--out", type=Path, default=ROOT / "docs", help="folder of the PNGs (default docs/)")
    p.add_argument("--settle", type=float, default=300.0, help="seconds to wait for the viewer (default 300)")
    args = p.parse_args(argv)

    from playwright.sync_api import sync_playwright

    if args.data:
        data = Path(args.data)
    else:
        from caml_seg.training.default_dataset import ensure_default_dataset

        data = ensure_default_dataset()
    runs = [Path(r) for r in args.runs] if args.runs else train_runs(args.work, args.epochs)
    if args.sequence is None:
        import json

        args.sequence = json.loads((data / "dataset.json").read_text())["sequences"][-1]
    frames = ["--sequences", args.sequence, "--max-frames", str(args.frames)]
    args.out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = launch_browser(pw)
        try:
            shoot(browser, ["view", str(data), *frames], args.out / "viewer_view.png", args.settle)
            shoot(browser, ["predict", *map(str, runs), "--data", str(data), *frames],
                  args.out / "viewer_predict.png", args.settle)
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

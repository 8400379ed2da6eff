"""Rerun recordings of `caml-seg view` / `predict`, checked by reading the saved .rrd back with
rerun's own reader, against truths computed here from the dataset files and the geometry."""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest
import rerun as rr
import torch
from rerun.chunk import RrdReader
from viz_world import (
    CLASSES,
    D_DEPTH,
    D_SIZE,
    FRAMES,
    G_DEPTH,
    G_SIZE,
    SEQS,
    blueprint_view_names,
    drone_pose,
    ground_pose,
    image_of,
    intrinsics,
    read_rrd,
    reference_miou,
    rgba,
    write_checkpoint,
    write_dataset,
)

from caml_seg.cli import main
from caml_seg.data.torch_dataset import SegmentationDataset, collate
from caml_seg.models import build_model, save_checkpoint

# --------------------------------------------------------------------------- fixtures


@pytest.fixture(autouse=True)
def strict_rerun():
    rr.set_strict_mode(True)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    rr.set_strict_mode(True)
    root = tmp_path_factory.mktemp("viz")
    write_dataset(root / "ds")
    write_checkpoint(root / "fcn.pt", "fcn")
    write_checkpoint(root / "caml.pt", "caml")
    return root


@pytest.fixture(scope="module")
def predicted(world):
    rrd = world / "predict.rrd"
    rc = main(["predict", str(world / "fcn.pt"), str(world / "caml.pt"), "--data", str(world / "ds"),
               "--rerun", f"save:{rrd}", "--strips", str(world / "strips"), "--point-stride", "1", "--quiet"])
    assert rc == 0
    return rrd, read_rrd(rrd)


@pytest.fixture(scope="module")
def viewed(world):
    rrd = world / "view.rrd"
    assert main(["view", str(world / "ds"), "--rerun", f"save:{rrd}", "--quiet"]) == 0
    return rrd, read_rrd(rrd)


# --------------------------------------------------------------------------- predict


def test_predict_recording_has_every_entity(predicted):
    _, rows = predicted
    expected = ["/", "/world", "/ground/error", "/log"]
    for role in ("ground", "aerial"):
        expected += [f"/{role}/rgb", f"/{role}/depth", f"/{role}/label", f"/world/{role}/camera",
                     f"/world/{role}/camera/image", f"/world/{role}/points/rgb", f"/world/{role}/points/class",
                     f"/world/{role}/trajectory"]
    for m in ("fcn", "caml"):
        expected += [f"/ground/pred/{m}", f"/ground/error/{m}", f"/metrics/miou/{m}", f"/metrics/miou_running/{m}"]
    missing = [e for e in expected if e not in rows]
    assert not missing, f"missing entities {missing}; have {sorted(rows)}"
    n = len(SEQS) * FRAMES
    for e in ("/ground/rgb", "/aerial/depth", "/ground/pred/fcn", "/world/aerial/camera", "/world/ground/points/class"):
        assert [r["frame"] for r in rows[e]] == list(range(n)), e
    # the unlabeled ego frame has a prediction but no error map and no mIoU point, and the
    # previous frame's truth and errors are cleared rather than left on screen as if current
    assert len(rows["/ground/pred/caml"]) == n
    for e in ("/ground/error/caml", "/ground/label"):
        images = [r["frame"] for r in rows[e] if "SegmentationImage:buffer" in r]
        clears = [r["frame"] for r in rows[e] if r.get("Clear:is_recursive")]
        assert images == [f for f in range(n) if f != n - 1] and clears == [n - 1], e
    assert len([r for r in rows["/metrics/miou/fcn"] if "Scalars:scalars" in r]) == n - 1
    assert len(rows["/world/ground/trajectory"]) == len(SEQS)


def test_miou_plot_draws_each_model_in_its_own_colour(predicted):
    """The plot's lines tell the models apart: a static style per series, the two models' colours
    distinct, each running line in its model's colour and named after it."""
    _, rows = predicted
    styles = {}
    for m in ("fcn", "caml"):
        for series in ("miou", "miou_running"):
            style = [r for r in rows[f"/metrics/{series}/{m}"] if "SeriesLines:colors" in r]
            assert len(style) == 1, (m, series, rows[f"/metrics/{series}/{m}"][:2])
            styles[(m, series)] = (style[0]["SeriesLines:colors"][0], style[0]["SeriesLines:names"][0])
    assert styles[("fcn", "miou")][0] != styles[("caml", "miou")][0]
    for m in ("fcn", "caml"):
        assert styles[(m, "miou")][0] == styles[(m, "miou_running")][0]
        assert styles[(m, "miou")][1] == m and styles[(m, "miou_running")][1] == f"{m} (running)"


def test_timelines(predicted):
    _, rows = predicted
    rgb = rows["/ground/rgb"]
    assert all({"frame", "time"} <= r.keys() for r in rgb)
    # seconds within a sequence, then the next sequence 1 s after the last frame of the previous
    expected = [0.0, 0.1, 0.2, 1.2, 1.3, 1.4]
    assert [r["time"] / 1e9 for r in rgb] == pytest.approx(expected)
    chunks = list(RrdReader(predicted[0]).stream())
    names = {n for c in chunks for n in c.timeline_names}
    assert {"frame", "time"} <= names


def test_annotation_context_has_class_names_and_colours(predicted):
    _, rows = predicted
    ctx = rows["/"][0]["AnnotationContext:context"][0]
    got = {c["class_id"]: c["class_description"]["info"] for c in ctx}
    for c in CLASSES:
        assert got[c["id"]]["label"] == c["name"]
        assert got[c["id"]]["color"] == rgba(c["color"])
    assert got[255]["label"] == "ignore"
    errors = {c["class_description"]["info"]["label"] for c in rows["/ground/error"][0]["AnnotationContext:context"][0]}
    assert errors == {"correct", "wrong", "unlabeled"}


def test_predictions_match_the_models_and_miou_matches_the_labels(predicted, world):
    """Predictions read back equal the models run on the training Dataset's batches, in the
    precision predict computes in by default (bf16 autocast on a CPU with native bf16, as training);
    per-frame mIoU read back equals mIoU recomputed here from the label PNGs on disk."""
    from caml_seg.core import precision

    dtype = precision.autocast_dtype(torch.device("cpu"), True)
    _, rows = predicted
    ds = SegmentationDataset(world / "ds", size=64, labeled_only=False)
    from caml_seg.models import load_checkpoint

    models = {m: load_checkpoint(world / f"{m}.pt")[0] for m in ("fcn", "caml")}
    for m, model in models.items():
        miou = {r["frame"]: r["Scalars:scalars"][0] for r in rows["/metrics/miou/fcn" if m == "fcn" else "/metrics/miou/caml"]
                if "Scalars:scalars" in r}
        for f in range(len(ds)):
            batch = collate([ds[f]])
            with torch.inference_mode(), precision.autocast(torch.device("cpu"), dtype):
                want = model(batch["inputs"], batch["present"]).argmax(1)[0].numpy()
            got, fmt = image_of(rows[f"/ground/pred/{m}"][f], "SegmentationImage")
            assert (fmt["width"], fmt["height"]) == (64, 64)
            np.testing.assert_array_equal(got, want)
            seq, i = divmod(f, FRAMES)
            path = world / "ds" / SEQS[seq] / "ground" / "label" / f"{i:06d}.png"
            if not path.exists():
                assert f not in miou
                continue
            label = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            assert miou[f] == pytest.approx(reference_miou(got, label, len(CLASSES)))
            (err_row,) = [r for r in rows[f"/ground/error/{m}"] if r["frame"] == f]
            err, _ = image_of(err_row, "SegmentationImage")
            np.testing.assert_array_equal(err == 1, (got != label) & (label != 255))
            np.testing.assert_array_equal(err == 2, label == 255)


def test_cameras_points_and_trajectories_are_in_the_world_frame(predicted, world):
    _, rows = predicted
    for f in range(len(SEQS) * FRAMES):
        i = f % FRAMES
        for role, T, (w, h) in (("ground", ground_pose(i), G_SIZE), ("aerial", drone_pose(i), (64, 64))):
            cam = rows[f"/world/{role}/camera"][f]
            np.testing.assert_allclose(cam["Transform3D:translation"][0], T[:3, 3], atol=1e-6)
            # rerun stores 3x3 matrices column-major
            np.testing.assert_allclose(np.reshape(cam["Transform3D:mat3x3"][0], (3, 3)).T, T[:3, :3], atol=1e-6)
            pin = rows[f"/world/{role}/camera/image"][f]
            assert pin["Pinhole:resolution"][0] == [w, h]
        ground_pts = np.asarray(rows["/world/ground/points/rgb"][f]["Points3D:positions"])
        drone_pts = np.asarray(rows["/world/aerial/points/class"][f]["Points3D:positions"])
        # the ground robot faces a wall 2 m ahead (+x); the drone, 5 m up, sees the floor (z = 0)
        np.testing.assert_allclose(ground_pts[:, 0], 0.5 * i + G_DEPTH, atol=1e-4)
        np.testing.assert_allclose(drone_pts[:, 2], 0.0, atol=1e-4)
        # every valid depth pixel is a point, the 8x8 hole is not (stride 1), in the image's colours
        assert len(ground_pts) == 64 * 64 - 64
        seq, k = divmod(f, FRAMES)
        rgb = cv2.cvtColor(cv2.imread(str(world / "ds" / SEQS[seq] / "ground" / "rgb" / f"{k:06d}.png")),
                           cv2.COLOR_BGR2RGB)
        keep = np.ones((64, 64), bool)
        keep[:8, :8] = False
        want = [rgba(c) for c in rgb[keep].tolist()]
        assert rows["/world/ground/points/rgb"][f]["Points3D:colors"] == want
        assert len(drone_pts) == 64 * 64
        # the drone's footprint: at 64x64, fx = 32, fy = 38.4, centre 31.5, seen from 5 m up
        np.testing.assert_allclose(drone_pts[:, 0].min(), 0.5 * i - 31.5 * D_DEPTH / 32, atol=1e-4)
        np.testing.assert_allclose(drone_pts[:, 1].max(), 31.5 * D_DEPTH / 38.4, atol=1e-4)
    for role, poses in (("ground", ground_pose), ("aerial", drone_pose)):
        strip = np.asarray(rows[f"/world/{role}/trajectory"][0]["LineStrips3D:strips"][0])
        np.testing.assert_allclose(strip, [poses(i)[:3, 3] for i in range(FRAMES)], atol=1e-6)


def test_pinhole_intrinsics_are_scaled_with_the_images(predicted):
    _, rows = predicted
    # drone: 48x40 native, shown at 64x64: fx scaled by 64/48, fy by 64/40, centre at the middle
    K = np.reshape(rows["/world/aerial/camera/image"][0]["Pinhole:image_from_camera"][0], (3, 3)).T
    np.testing.assert_allclose(K, [[24 * 64 / 48, 0, 31.5], [0, 24 * 64 / 40, 31.5], [0, 0, 1]], atol=1e-5)
    img, fmt = image_of(rows["/aerial/rgb"][0], "Image")
    assert img.shape == (64, 64, 3)


def test_blueprint_lays_out_every_view(predicted):
    path, _ = predicted
    assert RrdReader(path).blueprints(), "no blueprint in the recording"
    names = blueprint_view_names(path)
    for want in ("ground · rgb", "aerial (drone) · depth", "ground · ground truth", "prediction · fcn",
                 "prediction · caml", "error · caml", "3D · image colours", "3D · class colours", "mIoU"):
        assert want in names, f"{want!r} not among the blueprint's views {sorted(names)}"


# --------------------------------------------------------------------------- view


def test_view_shows_native_images_and_no_predictions(viewed, world):
    _, rows = viewed
    assert not any(p.startswith(("/metrics", "/ground/pred", "/ground/error")) for p in rows)
    img, fmt = image_of(rows["/aerial/rgb"][0], "Image")
    assert img.shape == (D_SIZE[1], D_SIZE[0], 3)
    depth, fmt = image_of(rows["/aerial/depth"][0], "DepthImage", np.uint16)
    assert depth.shape == (D_SIZE[1], D_SIZE[0]) and (depth == D_DEPTH * 1000).all()
    assert rows["/aerial/depth"][0]["DepthImage:meter"][0] == 1000.0
    K = np.reshape(rows["/world/aerial/camera/image"][0]["Pinhole:image_from_camera"][0], (3, 3)).T
    np.testing.assert_allclose(K, intrinsics(*D_SIZE), atol=1e-6)
    ctx = rows["/"][0]["AnnotationContext:context"][0]
    assert [c["class_description"]["info"]["label"] for c in ctx][:3] == [c["name"] for c in CLASSES]
    # points coloured by class use the drone's own labels
    ids = np.asarray(rows["/world/aerial/points/class"][0]["Points3D:class_ids"])
    # automatic stride: a 48x40 image is well under 10k points, so every pixel is one
    assert set(ids.tolist()) <= {0, 1, 2, 255} and len(ids) == D_SIZE[0] * D_SIZE[1]
    label = cv2.imread(str(world / "ds" / "seq_000" / "drone" / "label" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(ids, label.ravel())


def test_view_matches_the_files_on_disk(viewed, world):
    _, rows = viewed
    rgb = cv2.cvtColor(cv2.imread(str(world / "ds" / "seq_001" / "drone" / "rgb" / "000001.png")), cv2.COLOR_BGR2RGB)
    got, _ = image_of(rows["/aerial/rgb"][FRAMES + 1], "Image")
    np.testing.assert_array_equal(got, rgb)


def test_view_does_not_import_torch(world, tmp_path):
    """Browsing a dataset needs no model: `caml-seg view` starts without torch (1.3 s instead of
    4.8 s here), in a process of its own as a user runs it."""
    import subprocess
    import sys

    rrd = tmp_path / "view.rrd"
    code = ("import sys\nfrom caml_seg.cli import main\n"
            f"rc = main(['view', {str(world / 'ds')!r}, '--max-frames', '2', '--rerun', 'save:{rrd}', '--quiet'])\n"
            "print(rc, sorted(m for m in ('torch', 'torchvision', 'segmentation_models_pytorch') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.split("\n")[-2] == "0 []", done.stdout + done.stderr
    assert sum(1 for _ in RrdReader(rrd).stream()) > 0


def test_recording_is_streamed_to_disk_while_logging(world, tmp_path):
    """Frames reach the disk as they are logged, not at the end (under a temporary name, which
    becomes the recording's path when it is complete)."""
    from caml_seg.data.format import DatasetReader
    from caml_seg.viz.blueprint import default_blueprint
    from caml_seg.viz.sinks import Sink, parse_target
    from caml_seg.viz.stream import stream

    rrd = tmp_path / "s.rrd"
    rec = rr.RecordingStream("caml-seg")
    sink = Sink(parse_target(f"save:{rrd}"), rec, default_blueprint({"ground": "ground"}), log=lambda m: None)
    sizes = []

    def progress(_):
        rec.flush()
        sizes.append(sink.partial.stat().st_size)
        assert not rrd.exists()

    reader = DatasetReader(world / "ds")
    stats = stream(rec, reader, reader.sequences, progress=progress)
    sink.close()
    assert stats.frames == len(SEQS) * FRAMES
    assert all(b > a for a, b in zip(sizes, sizes[1:], strict=False)), sizes
    assert rrd.stat().st_size >= sizes[-1] and not sink.partial.exists()


# --------------------------------------------------------------------------- sinks and bad input


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port):
    """Local addresses (hex ip) listening on ``port``, from the kernel's own table."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                ip, p = local.rsplit(":", 1)
                if state == "0A" and int(p, 16) == port:
                    out.add(ip)
    return out


def test_serve_listens_on_localhost_only(world):
    from caml_seg.viz.sinks import RerunServer

    grpc, web = free_port(), free_port()
    server = RerunServer(bind="127.0.0.1", grpc_port=grpc, web_port=web)
    try:
        assert listening(grpc) == {"0100007F"}  # 127.0.0.1, and no 0.0.0.0 / ::
        assert listening(web) == {"0100007F"}
    finally:
        server.stop()
    assert server.proc.returncode is not None


def test_view_serve_no_wait_serves_the_viewer_while_it_streams_then_stops(world, capsys):
    """`view --rerun serve --no-wait`: while it streams, the kernel's table shows both ports open on
    127.0.0.1 and the web port answers with Rerun's web viewer; it prints where to open it; once
    it returns, nothing listens on either port."""
    import threading
    import urllib.request

    grpc, web = free_port(), free_port()
    seen, pages, done = set(), [], threading.Event()
    # straight to 127.0.0.1, whatever proxy the process's environment named when urllib's default opener
    # was built (the ImageNet-weights tests point downloads at a refusing proxy; urllib keeps that opener)
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))

    def watch():
        while not done.is_set():
            seen.update(("grpc", ip) for ip in listening(grpc))
            seen.update(("web", ip) for ip in listening(web))
            try:
                with direct.open(f"http://127.0.0.1:{web}/", timeout=0.5) as page:
                    pages.append((page.status, page.read(4096)))
            except OSError:
                pass
            time.sleep(0.01)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        rc = main(["view", str(world / "ds"), "--rerun", "serve", "--port", str(grpc), "--web-port", str(web),
                   "--no-wait", "--quiet"])
    finally:
        done.set()
        watcher.join()
    assert rc == 0
    assert seen == {("grpc", "0100007F"), ("web", "0100007F")}
    assert pages and all(status == 200 for status, _ in pages)
    assert b"Rerun SDK-bundled web viewer" in pages[0][1]
    url = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    assert f"rerun: web viewer at http://127.0.0.1:{web}/?url={url}" in capsys.readouterr().err
    assert listening(grpc) == set() and listening(web) == set()


@pytest.mark.parametrize("argv, needle", [
    (["view", "{ds}", "--rerun", "nowhere"], "expected save:PATH"),
    (["view", "{ds}", "--rerun", "save:/no/such/folder/x.rrd"], "does not exist"),
    (["view", "{root}/missing", "--rerun", "save:{root}/m.rrd"], "does not exist"),
    (["view", "{ds}", "--rerun", "save:{root}/x.rrd", "--sequences", "seq_999"], "seq_999"),
    (["view", "{ds}", "--rerun", "save:{root}/x.rrd", "--max-frames", "0"], "--max-frames"),
    (["view", "{ds}", "--rerun", "save:{root}/x.rrd", "--every", "0"], "--every"),
    (["view", "{ds}", "--rerun", "save:{root}"], "is a folder"),
    (["view", "{ds}", "--strips", "{ds}/dataset.json"], "not a folder"),
    (["predict", "{root}/nope.pt", "--data", "{ds}", "--rerun", "save:{root}/x.rrd"], "checkpoint not found"),
    (["predict", "{root}/k5.pt", "--data", "{ds}", "--rerun", "save:{root}/x.rrd"], "5 classes"),
    (["predict", "{root}/fcn.pt", "{root}/s32.pt", "--data", "{ds}", "--rerun", "save:{root}/x.rrd"], "--size"),
    (["view", "{ds}", "--rerun", "spawn"], "display"),
])
def test_bad_input_exits_2_with_a_message(world, capsys, monkeypatch, argv, needle):
    if not (world / "k5.pt").exists():
        torch.manual_seed(0)
        m = build_model("fcn", "student", 5, encoder="tiny")  # a class count, not a model, is refused
        save_checkpoint({"build": m.build_args, "inputs": [list(x) for x in m.inputs], "classes": [],
                         "size": 64, "state_dict": m.state_dict()}, world / "k5.pt")
        write_checkpoint(world / "s32.pt", "fcn", size=32)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    args = [a.format(ds=world / "ds", root=world) for a in argv] + ["--quiet"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


# --------------------------------------------------------------------------- PNG strips


def test_strips_hold_input_truth_each_model_errors_and_legend(predicted, world):
    strips = sorted((world / "strips").glob("*.png"))
    assert [p.name for p in strips] == [f"{s}_{i:06d}.png" for s in SEQS for i in range(FRAMES)]
    img = cv2.cvtColor(cv2.imread(str(strips[1])), cv2.COLOR_BGR2RGB)
    label = cv2.imread(str(world / "ds" / "seq_000" / "ground" / "label" / "000001.png"), cv2.IMREAD_UNCHANGED)
    rgb = cv2.cvtColor(cv2.imread(str(world / "ds" / "seq_000" / "ground" / "rgb" / "000001.png")), cv2.COLOR_BGR2RGB)
    colours = np.zeros((256, 3), np.uint8)
    for c in CLASSES:
        colours[c["id"]] = c["color"]

    def found(tile):
        big = cv2.resize(tile, (192, 192), interpolation=cv2.INTER_NEAREST)
        return cv2.matchTemplate(img, big, cv2.TM_SQDIFF).min() == 0

    assert found(rgb), "the input image is not in the strip"
    assert found(colours[label]), "the ground truth is not in the strip"
    # six tiles: input | GT | fcn | caml | error fcn | error caml, 192 px each with 4 px gaps
    assert img.shape[1] == 6 * 192 + 7 * 4
    legend = img[-40:]
    for c in CLASSES:
        assert (legend == c["color"]).all(axis=2).sum() > 20, f"{c['name']} swatch missing from the legend"


def test_view_strips_show_both_robots(world, tmp_path):
    assert main(["view", str(world / "ds"), "--strips", str(tmp_path), "--max-frames", "1", "--quiet"]) == 0
    (strip,) = tmp_path.glob("*.png")
    img = cv2.imread(str(strip))
    # ground 64x64 and drone 48x40, each as rgb | depth | labels at 192 px high
    assert img.shape[1] == 3 * 192 + 3 * round(48 * 192 / 40) + 7 * 4


def test_predict_miou_over_the_frames_equals_caml_seg_eval(world):
    """The running mIoU predict reports at the end is the dataset-level mIoU `caml-seg eval` computes."""
    from caml_seg.data.format import DatasetReader
    from caml_seg.models import load_checkpoint
    from caml_seg.training.evaluate import evaluate
    from caml_seg.viz.stream import NamedModel, stream

    model, info = load_checkpoint(world / "fcn.pt")
    reader = DatasetReader(world / "ds")
    stats = stream(None, reader, reader.sequences, size=64, models=[NamedModel("fcn", model, info)], point_stride=0)
    # both in fp32: in bf16 the logits depend on the batch (predict streams single frames, eval
    # batches of 16), and this test is about how the mIoU is accumulated, not about precision
    result = evaluate(world / "fcn.pt", world / "ds", workers=0, device="cpu", progress=False, amp=False)[0]
    assert stats.labeled == len(SEQS) * FRAMES - 1
    assert stats.miou["fcn"] == pytest.approx(result["miou"], abs=1e-6)

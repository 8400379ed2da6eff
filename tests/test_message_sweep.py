"""`caml-seg experiment --sweep message=...`: the CAML student with each message setting, from one
teacher, end to end on tiny data, and its section of the results file."""

from __future__ import annotations

import json

import cv2
import pytest
import torch

from caml_seg.cli import main
from caml_seg.core.errors import UsageError
from caml_seg.experiment.message_sweep import BEGIN, END, Point, parse_points


def test_points_are_parsed_with_their_bytes_and_bad_ones_refused():
    points = parse_points("64,8x4,x2,none")
    # the uncompressed point comes first, listed or not, and once
    assert [p.token for p in points] == ["none", "64", "8x4", "x2"]
    assert [(p.channels, p.bits) for p in points] == [(None, None), (64, None), (8, 4), (None, 2)]
    assert points[2].overrides == ("message_channels=8", "message_bits=4")
    assert points[3].overrides == ("message_bits=2",) and points[0].overrides == ()
    # bytes by hand, ResNet-18's 512 channels: 96² → a 3×3 map, 224² → 7×7
    assert points[0].bytes(512, 96) == 512 * 9 * 4 == 18432 and points[0].bytes(512, 224) == 512 * 49 * 4
    assert points[1].bytes(512, 96) == 64 * 9 * 4 == 2304
    assert points[2].bytes(512, 96) == (8 * 9 + 1) // 2 + 8 == 44  # 72 codes two to a byte + scale, offset
    assert points[2].bytes(512, 224) == (8 * 49 + 1) // 2 + 8 == 204
    assert points[3].bytes(512, 96) == 512 * 9 // 4 + 8 == 1160
    for bad in ("none", "", "64,", "0", "8x3", "8x", "x", "abc", "8x4x2", "-8"):
        with pytest.raises(UsageError):
            parse_points(bad)


@pytest.mark.parametrize("extra", [["--noise", "1,3"], ["--sweep", "message=8x3"], ["--sweep", "message=none"],
                                   ["--sweep", "message=8", "--degrade", "haze:0"],
                                   ["--sweep", "message=8", "--noise", "1,1"],
                                   ["--sweep", "message=8", "--noise", "1,5"],
                                   ["--sweep", "message=8", "--only", "caml"]])
def test_bad_message_sweeps_are_refused_before_any_work(tmp_path, monkeypatch, capsys, extra):
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    assert main(["experiment", *extra, "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "r.md")]) == 2
    err = capsys.readouterr().err
    assert any(flag in err for flag in ("--noise", "--sweep", "--degrade", "--only")), err
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists() and not (tmp_path / "r.md").exists()


@pytest.mark.slow
def test_a_tiny_message_sweep_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    out, report = tmp_path / "runs", tmp_path / "results.md"
    report.write_text("# Results\n\nkept above\n\n" + BEGIN + "\nold section\n" + END + "\n")
    args = ["experiment", "--sweep", "message=4x2", "--noise", "0,3", "--worlds", "outdoor", "--seeds", "0",
            "--frames", "2", "--sequences", "2", "--test-sequences", "1", "--gen-size", "48",
            "--pretrain-sequences", "0", "--out", str(out), "--results", str(report), "--quiet",
            "epochs=1", "size=48", "batch_size=4", "progress=false", "encoder=tiny"]
    assert main(args) == 0
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["sweep"] == "message" and sweep["levels"] == [0.0, 3.0] and set(sweep["results"]) == {"0", "3"}
    full = sweep["full_channels"]
    ckpt = lambda p: torch.load(p, map_location="cpu", weights_only=False)  # noqa: E731
    for level in ("0", "3"):
        seed = out / f"noise{level}" / "outdoor" / "seed0"
        # one teacher per world and seed: the message student's is caml's, byte for byte
        assert (seed / "caml_msg_4x2" / "teacher.pt").read_bytes() == (seed / "caml" / "teacher.pt").read_bytes()
        build = ckpt(seed / "caml_msg_4x2" / "student.pt")["build"]
        assert build["message_channels"] == 4 and build["message_bits"] == 2
        assert ckpt(seed / "caml" / "student.pt")["build"].get("message_channels") is None
        res = sweep["results"][level]
        world = res["worlds"]["outdoor"]
        meta = json.loads((tmp_path / "data" / world["data"].rsplit("/", 1)[-1] / "dataset.json").read_text())["meta"]
        assert meta["noise"]["severity"] == float(level)  # each severity trains on worlds made at it
        assert set(world["test"]["rows"]) == {"caml", "caml_teacher", "caml_ground", "caml_control", "caml_msg_4x2",
                                              "caml_msg_4x2_control", "caml_msg_4x2_ground"}
    # the points' bytes: the tiny encoder's stride-32 map at 48² is 2×2
    side = 2
    assert [p["bytes"] for p in sweep["points"]] == [4 * full * side * side, (4 * side * side * 2 + 7) // 8 + 8]
    text = report.read_text()
    assert text.count(BEGIN) == 1 and "old section" not in text and text.index("kept above") < text.index(BEGIN)
    section = text.split(BEGIN)[1].split(END)[0]
    assert "### outdoor, ground sensor severity 3" in section and "### outdoor, ground sensor severity 0" in section
    row = next(ln for ln in section.split("severity 3")[1].splitlines() if ln.startswith("| `4x2`: 4 ch, 2-bit "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    t = sweep["results"]["3"]["worlds"]["outdoor"]["test"]["rows"]
    # its columns: the student's test mIoU, its difference to the uncompressed student, the control
    assert cells[1] == "12" and cells[5] == f"{100 * t['caml_msg_4x2'][0]['miou']:.1f}"
    assert cells[6] == f"{100 * (t['caml_msg_4x2'][0]['miou'] - t['caml'][0]['miou']):+.1f}"
    assert cells[8] == f"{100 * (t['caml_msg_4x2'][0]['miou'] - t['caml_msg_4x2_control'][0]['miou']):+.1f}"
    plot = cv2.imread(str(tmp_path / "results_message.png"))  # a real figure, decoded by OpenCV
    assert plot is not None and plot.shape[0] > 200 and plot.shape[1] > 300 and plot.std() > 10
    # a rerun trains nothing, and the report can be written again from sweep.json alone
    written = {p: p.stat().st_mtime_ns for p in out.rglob("*.pt")}
    assert main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in written} == written
    report.unlink()
    assert main(["experiment", "--report-from", str(out / "sweep.json"), "--results", str(report)]) == 0
    assert text.split(BEGIN)[1] == report.read_text().split(BEGIN)[1]
    assert Point(8, 4).token == "8x4"

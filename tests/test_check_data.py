"""check-data finds each kind of corruption, naming the file, and passes a clean dataset."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from caml_seg.cli import main
from caml_seg.data import DatasetWriter
from caml_seg.data.check import check_dataset

CLASSES = [{"id": i, "name": n, "color": [i * 40, 0, 0]} for i, n in enumerate(["floor", "wall", "box"])]
AGENTS = [{"name": "ground", "role": "ground", "modalities": ["rgb", "depth"]},
          {"name": "drone", "role": "aerial", "modalities": ["rgb", "depth"]}]
K = [[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]]


@pytest.fixture(scope="module")
def clean_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    rng = np.random.default_rng(0)
    w = DatasetWriter(root, name="t", source="synthetic", classes=CLASSES, agents=AGENTS, ego="ground",
                      sequences=["seq_000", "seq_001"])
    for seq in ("seq_000", "seq_001"):
        for i in range(3):
            agents = {}
            for name in ("ground", "drone"):
                agents[name] = {
                    "stamp": i / 30, "K": K, "T_world_cam": np.eye(4),
                    "rgb": rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
                    "depth": rng.integers(1, 5000, (24, 32), dtype=np.uint16),
                    "label": rng.integers(0, 3, (24, 32), dtype=np.uint8),
                    "clean_depth": rng.integers(1, 5000, (24, 32), dtype=np.uint16),
                }
            w.write_frame(seq, i, i / 30, agents)
    return root


@pytest.fixture
def ds(clean_dataset, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(clean_dataset, dst)
    return dst


def problems_of(root):
    return [(p.path.relative_to(root).as_posix(), p.message) for p in check_dataset(root)]


def test_clean_dataset_passes(clean_dataset, capsys):
    assert check_dataset(clean_dataset) == []
    assert main(["check-data", str(clean_dataset)]) == 0
    assert "clean" in capsys.readouterr().err


def test_truncated_png(ds, capsys):
    f = ds / "seq_000/ground/rgb/000001.png"
    f.write_bytes(f.read_bytes()[:-40])
    assert problems_of(ds) == [("seq_000/ground/rgb/000001.png", "not a complete PNG file (truncated or not PNG)")]
    assert main(["check-data", str(ds)]) == 2
    assert "seq_000/ground/rgb/000001.png" in capsys.readouterr().out


def test_unreadable_garbage_png(ds):
    (ds / "seq_001/drone/depth/000000.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30 + b"\0\0\0\0IEND\xaeB`\x82")
    [(path, msg)] = problems_of(ds)
    assert path == "seq_001/drone/depth/000000.png" and "not a readable PNG" in msg


def test_depth_stored_as_8_bit(ds):
    cv2.imwrite(str(ds / "seq_000/drone/depth/000002.png"), np.full((24, 32), 7, np.uint8))
    assert problems_of(ds) == [("seq_000/drone/depth/000002.png", "depth image has dtype uint8, expected uint16")]


def test_rgb_with_one_channel_and_wrong_size(ds):
    cv2.imwrite(str(ds / "seq_000/ground/rgb/000000.png"), np.zeros((24, 32), np.uint8))
    cv2.imwrite(str(ds / "seq_001/ground/label/000002.png"), np.zeros((12, 32), np.uint8))
    got = problems_of(ds)
    assert ("seq_000/ground/rgb/000000.png", "rgb image has 1 channel(s), expected 3") in got
    assert ("seq_001/ground/label/000002.png", "size 32x12 differs from this frame's other images 32x24") in got
    assert len(got) == 2


def test_label_ids_outside_class_table(ds):
    lab = np.zeros((24, 32), np.uint8)
    lab[0, 0], lab[0, 1], lab[0, 2] = 7, 255, 3
    cv2.imwrite(str(ds / "seq_001/ground/label/000001.png"), lab)
    assert problems_of(ds) == [("seq_001/ground/label/000001.png",
                                "label ids [3, 7] are outside the class table (0..2, 255 = ignore)")]


def test_non_finite_pose_and_intrinsics(ds):
    f = ds / "seq_000/frames.jsonl"
    lines = f.read_text().splitlines()
    line = json.loads(lines[1])
    line["agents"]["drone"]["T_world_cam"][0][3] = float("nan")
    line["agents"]["ground"]["K"][0][0] = float("inf")
    lines[1] = json.dumps(line)
    f.write_text("\n".join(lines) + "\n")
    got = problems_of(ds)
    assert ("seq_000/frames.jsonl", "line 2: agent 'ground' 'K' holds non-finite values") in got
    assert ("seq_000/frames.jsonl", "line 2: agent 'drone' 'T_world_cam' holds non-finite values") in got
    assert len(got) == 2


def test_unparsable_line_missing_key_and_missing_files(ds):
    f = ds / "seq_001/frames.jsonl"
    lines = f.read_text().splitlines()
    lines[0] = lines[0][:25]
    bad = json.loads(lines[2])
    del bad["agents"]["drone"]["K"]
    lines[2] = json.dumps(bad)
    f.write_text("\n".join(lines) + "\n")
    (ds / "seq_000/ground/depth/000002.png").unlink()  # clean copy still there
    for kind in ("rgb", "depth", "clean/depth"):
        (ds / f"seq_000/drone/{kind}/000001.png").unlink()
    got = problems_of(ds)
    assert got[0] == ("seq_000/drone", "line 2: agent 'drone' is listed at frame 1 but none of its rgb/depth images '000001.png' exist")
    assert got[1] == ("seq_000/ground/depth/000002.png", "missing (its clean copy exists)")
    assert got[2][0] == "seq_001/frames.jsonl" and got[2][1].startswith("line 1 is not valid JSON")
    assert got[3] == ("seq_001/frames.jsonl", "line 3: agent 'drone' is missing ['K']")
    assert len(got) == 4


def test_sequence_listed_but_absent_and_bad_dataset_json(ds, capsys):
    shutil.rmtree(ds / "seq_001")
    assert problems_of(ds) == [("seq_001", "sequence listed in dataset.json but its folder is absent")]
    (ds / "dataset.json").write_text("{not json")
    [(path, msg)] = problems_of(ds)
    assert path == "dataset.json" and msg.startswith("is not valid JSON")
    assert main(["check-data", str(ds / "nowhere")]) == 2
    assert "dataset folder does not exist" in capsys.readouterr().out

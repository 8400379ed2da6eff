"""import-coped on bad input: exit 2, a message that names what is wrong, no traceback (bags written
with rosbags' own Writer by test_coped_bags' helpers)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_coped_bags import G_COLOR, G_DEPTH, G_ODOM, H, W, expected_frames, make_bags, run_import

from caml_seg.cli import main
from caml_seg.data import DatasetReader


@pytest.fixture(scope="module")
def good_bags(tmp_path_factory):
    return make_bags(tmp_path_factory.mktemp("good") / "bags")


def _fails(capsys, args, *needles):
    rc = main(["import-coped", "--quiet", *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err
    return err


def test_unknown_robot_lists_the_robots_there(good_bags, tmp_path, capsys):
    _fails(capsys, ["--bags", str(good_bags), "--ground", "wilbur", "--aerial", "race1", "--out", str(tmp_path / "o")],
           "'wilbur'", "race1:", "wanda:")


def test_missing_topic_lists_the_topics_there(tmp_path, capsys):
    bags = make_bags(tmp_path / "bags", drop_topic=G_DEPTH)
    _fails(capsys, ["--bags", str(bags), "--ground", "wanda", "--aerial", "race1", "--out", str(tmp_path / "o")],
           G_DEPTH, "--ground-depth-topic", G_COLOR, G_ODOM)


def test_topic_override(tmp_path, capsys):
    bags = make_bags(tmp_path / "bags", rename={G_DEPTH: "/wanda/depth/compressed"})
    assert run_import(bags, tmp_path / "ds", "--ground-depth-topic", "/wanda/depth/compressed") == 0
    assert [f["index"] for f in DatasetReader(tmp_path / "ds").frames("NYUARPL")] == expected_frames()[0]
    _fails(capsys, ["--bags", str(bags), "--ground", "wanda", "--aerial", "race1", "--out", str(tmp_path / "o"),
                    "--ground-depth-topic", G_COLOR], "same topic")


def test_no_overlap_in_time(tmp_path, capsys):
    bags = make_bags(tmp_path / "bags", aerial_shift=500.0)
    _fails(capsys, ["--bags", str(bags), "--ground", "wanda", "--aerial", "race1", "--out", str(tmp_path / "o")],
           "do not overlap in time", "--aerial-clock-offset")


def test_sequence_without_the_aerial_robot_is_skipped(tmp_path, capsys):
    bags = make_bags(tmp_path / "bags")
    make_bags(tmp_path / "bags", aerial_robot="race5", sequence="HOUSEA")
    rc = main(["import-coped", "--bags", str(bags), "--ground", "wanda", "--aerial", "race1",
               "--out", str(tmp_path / "ds"), "--workers", "0"])
    assert rc == 0
    assert "skipping sequence HOUSEA" in capsys.readouterr().err
    assert DatasetReader(tmp_path / "ds").sequences == ["NYUARPL"]
    _fails(capsys, ["--bags", str(bags / "HOUSEA"), "--ground", "wanda", "--aerial", "race1",
                    "--out", str(tmp_path / "o")], "'race1'", "race5:")


def test_not_a_bag_and_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _fails(capsys, ["--bags", str(tmp_path / "empty"), "--ground", "wanda", "--aerial", "race1",
                    "--out", str(tmp_path / "o")], "holds no .bag files")
    (tmp_path / "junk" / "data").mkdir(parents=True)
    (tmp_path / "junk" / "data" / "x.bag").write_bytes(b"not a bag at all")
    _fails(capsys, ["--bags", str(tmp_path / "junk"), "--ground", "wanda", "--aerial", "race1",
                    "--out", str(tmp_path / "o")], "x.bag", "not a readable ROS1 bag")


def test_bad_options(good_bags, tmp_path, capsys):
    base = ["--bags", str(good_bags), "--ground", "wanda", "--aerial", "race1", "--out", str(tmp_path / "o")]
    _fails(capsys, [*base, "--max-dt", "-1"], "--max-dt")
    _fails(capsys, [*base, "--stride", "0"], "--stride")
    _fails(capsys, [*base, "--aerial-to-ground", "1,2,3"], "--aerial-to-ground", "7 numbers")
    _fails(capsys, [*base[:4], "--aerial", "wanda", *base[6:]], "both 'wanda'")
    (tmp_path / "k.yaml").write_text("foo: 1\n")
    _fails(capsys, [*base, "--aerial-intrinsics", str(tmp_path / "k.yaml")], "k.yaml", "no intrinsics")


def test_bad_labels(good_bags, tmp_path, capsys):
    base = ["--bags", str(good_bags), "--ground", "wanda", "--aerial", "race1", "--out", str(tmp_path / "o")]
    labels = tmp_path / "labels"
    labels.mkdir()
    _fails(capsys, [*base, "--labels", str(labels)], "class map")
    (labels / "classes.json").write_text(json.dumps([{"id": 0, "name": "a"}, {"id": 2, "name": "b"}]))
    _fails(capsys, [*base, "--labels", str(labels)], "contiguous")
    (labels / "classes.json").write_text(json.dumps([{"id": 0, "name": "a"}, {"id": 1, "name": "b"}]))
    cv2.imwrite(str(labels / "000000.png"), np.full((H, W), 7, np.uint8))
    _fails(capsys, [*base, "--labels", str(labels), "--out", str(tmp_path / "o2")], "000000.png", "[7]")
    (labels / "000000.png").unlink()
    cv2.imwrite(str(labels / "frame_a.png"), np.zeros((H, W), np.uint8))
    _fails(capsys, [*base, "--labels", str(labels), "--out", str(tmp_path / "o3")], "frame_a.png")

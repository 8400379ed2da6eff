"""`caml-seg stats` on a tiny dataset whose class counts are known by construction."""

from __future__ import annotations

import numpy as np

from caml_seg.cli import main
from caml_seg.data.format import DatasetWriter

CLASSES = [{"id": 0, "name": "floor", "color": [1, 1, 1]}, {"id": 1, "name": "door", "color": [2, 2, 2]},
           {"id": 2, "name": "person", "color": [3, 3, 3]}, {"id": 3, "name": "wall", "color": [4, 4, 4]},
           {"id": 4, "name": "sky", "color": [5, 5, 5]}]


def _dataset(root):
    """Ground (ego): 10 frames of 10×10 px, all floor but a 2×2 door in frames 0–2, one person
    pixel in frame 0 and an ignored (255) first row in frames 0–4: 950 labelled pixels, 12 door,
    1 person, 937 floor. Drone: frames 0–4 only, all wall. Declared: floor, door, person, wall."""
    w = DatasetWriter(root, name="tiny", source="synthetic", classes=CLASSES, ego="ground", sequences=["a", "b"],
                      agents=[{"name": "ground", "role": "ground", "modalities": ["rgb"]},
                              {"name": "drone", "role": "aerial", "modalities": ["rgb"]}],
                      meta={"world_classes": [0, 1, 2, 3]})
    for i in range(10):
        g = np.zeros((10, 10), np.uint8)
        if i < 3:
            g[4:6, 4:6] = 1
        if i == 0:
            g[9, 9] = 2
        if i < 5:
            g[0] = 255
        agents = {"ground": {"stamp": 0.0, "K": np.eye(3), "T_world_cam": np.eye(4), "label": g}}
        if i < 5:
            agents["drone"] = {"stamp": 0.0, "K": np.eye(3), "T_world_cam": np.eye(4),
                               "label": np.full((10, 10), 3, np.uint8)}
        w.write_frame("a" if i < 6 else "b", i, i / 5, agents)  # two sequences, 6 + 4 frames
    return root


def test_counts_match_the_construction(tmp_path):
    from sim_worlds.class_stats import dataset_stats

    s = dataset_stats(_dataset(tmp_path / "d"))
    g, d = s.agents["ground"], s.agents["drone"]
    assert (g.frames, d.frames) == (10, 5)
    assert [g.frame_share(k) for k in range(5)] == [1.0, 0.3, 0.1, 0.0, 0.0]
    assert [g.pixel_share(k) for k in range(5)] == [937 / 950, 12 / 950, 1 / 950, 0.0, 0.0]
    assert (d.frame_share(3), d.pixel_share(3), d.frame_share(0)) == (1.0, 1.0, 0.0)
    # person: in 10 % of frames but 0.105 % of pixels; wall: never seen by the ground robot
    assert [m.split(":")[0] for m in s.misses()] == ["person", "wall"]
    assert [m.split(":")[0] for m in s.misses(min_frames=0.0, min_pixels=0.001)] == ["wall"]  # person: 0.00105


def test_command_prints_the_table_and_check_fails_on_rare_classes(tmp_path, capsys):
    root = _dataset(tmp_path / "d")
    assert main(["stats", str(root), "--markdown"]) == 0
    out = capsys.readouterr().out
    assert "| 1 | door | 30 | 1.26 | 0 | 0.00 | yes |" in out
    assert "| 2 | person | 10 | 0.11 (low) | 0 | 0.00 | yes |" in out
    assert "| 3 | wall | 0 | 0.00 (low) | 100 | 100.00 | yes |" in out
    assert "| 4 |" not in out  # neither declared nor seen
    assert "2 declared classes below the target" in out
    assert main(["stats", str(root), "--check"]) == 1
    assert main(["stats", str(root), "--check", "--min-frames", "0", "--min-pixels", "0"]) == 0
    assert main(["stats", str(tmp_path / "absent")]) == 2  # a clear DataError, no traceback
    assert "dataset folder does not exist" in capsys.readouterr().err

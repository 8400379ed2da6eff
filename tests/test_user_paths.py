"""Options and refusals a user meets that the other files do not reach: eval's --split, a run whose
dataset has moved, train --resume's refusals, generate's --shard, --noise-json and range checks.
Each on the tiny world or a few 32² frames, against counts and files worked out here."""

from __future__ import annotations

import json
import shutil

import pytest
import yaml

from caml_seg.cli import main

# --------------------------------------------------------------------------- eval --split


def _eval(run, tmp_path, capsys, *extra):
    out = tmp_path / "e.json"
    out.unlink(missing_ok=True)
    # fp32, one frame a batch: a frame's prediction does not depend on the frames beside it
    rc = main(["eval", str(run), "--quiet", "--workers", "0", "--batch-size", "1", "--no-amp", "--json", str(out),
               *map(str, extra)])
    cap = capsys.readouterr()
    return rc, cap.out + cap.err, (json.loads(out.read_text()) if rc == 0 else None)


def test_eval_split_picks_the_runs_recorded_sequences(runs, tiny_dataset, tmp_path, capsys):
    """The run trained on seq_000 and seq_001 and validated on seq_002, eight labelled frames each
    (conftest): --split train is 16 frames, val 8, all 24; and every labelled pixel counts once,
    so the overall pixel accuracy of all is the frame-weighted mean of the two parts (every frame
    has the same 64 x 62 labelled pixels: its top two rows are ignore)."""
    run = runs("fcn")
    parts = {}
    for split, seqs in (("train", ["seq_000", "seq_001"]), ("val", ["seq_002"]), ("all", None)):
        rc, out, r = _eval(run, tmp_path, capsys, "--data", tiny_dataset, "--split", split)
        assert rc == 0, out
        assert r["split"] == split and r["frames"] == 8 * (len(seqs) if seqs else 3)
        assert r["sequences"] == (seqs or ["seq_000", "seq_001", "seq_002"])
        parts[split] = r
    assert parts["all"]["aacc"] == pytest.approx((16 * parts["train"]["aacc"] + 8 * parts["val"]["aacc"]) / 24,
                                                 abs=1e-9)
    # without --data: the dataset the run records, on its validation split
    rc, out, r = _eval(run, tmp_path, capsys)
    assert rc == 0 and r["split"] == "val" and r["data"] == str(tiny_dataset) and r["frames"] == 8
    assert "(val split; --data DIR evaluates on another)" in out
    assert r["aacc"] == parts["val"]["aacc"]
    # a checkpoint away from its run's config.yaml has no split to pick; an unknown split is refused
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(run / "student.pt", alone / "student.pt")
    rc, out, _ = _eval(alone / "student.pt", tmp_path, capsys, "--data", tiny_dataset, "--split", "val")
    assert rc == 2 and f"--split val needs the run's config.yaml next to {alone / 'student.pt'}" in out
    assert "Traceback" not in out
    with pytest.raises(SystemExit) as exit_:
        main(["eval", str(run), "--data", str(tiny_dataset), "--split", "tset"])
    assert exit_.value.code == 2 and "invalid choice: 'tset'" in capsys.readouterr().err
    # a split by sequence has no test part: --split test is for time blocks
    rc, out, _ = _eval(run, tmp_path, capsys, "--data", tiny_dataset, "--split", "test")
    assert rc == 2 and "has no test part" in out and "Traceback" not in out


def test_eval_and_predict_of_a_run_whose_dataset_moved(runs, tiny_dataset, tmp_path, capsys):
    """The run folder records where its data was; once that folder has moved, eval and predict
    without --data say so and how to go on, and --data the new place works."""
    here, moved, run = tmp_path / "here", tmp_path / "moved", tmp_path / "run"
    shutil.copytree(tiny_dataset, here)
    run.mkdir()
    shutil.copy(runs("fcn") / "student.pt", run / "student.pt")
    cfg = yaml.safe_load((runs("fcn") / "config.yaml").read_text())
    cfg["data"]["path"] = str(here)
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    rc, out, r = _eval(run, tmp_path, capsys)
    assert rc == 0 and r["data"] == str(here), out
    here.rename(moved)
    want = f"{run} was trained on {here}, which is not a dataset folder from here"
    rc, out, _ = _eval(run, tmp_path, capsys)
    assert rc == 2 and want in out and "give the dataset with --data DIR" in out and "Traceback" not in out
    strips = tmp_path / "strips"
    assert main(["predict", str(run), "--strips", str(strips), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert want in err and "Traceback" not in err and not strips.exists()
    rc, out, r = _eval(run, tmp_path, capsys, "--data", moved)
    assert rc == 0 and r["data"] == str(moved) and r["frames"] == 24
    assert main(["predict", str(run), "--data", str(moved), "--strips", str(strips), "--quiet", "--max-frames",
                 "2"]) == 0
    assert len(list(strips.glob("*.png"))) == 2


# --------------------------------------------------------------------------- train --resume


def test_train_resume_refusals(tmp_path, capsys):
    assert main(["train", "--resume", "epochs=2"]) == 2
    assert "--resume needs --out RUN" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--out", str(empty), "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"{empty / 'config.yaml'}: missing: nothing to resume in this folder" in err and "Traceback" not in err
    assert list(empty.iterdir()) == []


# --------------------------------------------------------------------------- generate

GEN = ["generate", "--world", "indoor", "--frames", "2", "--size", "32", "--noise", "0", "--no-progress"]


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_generate_shards_write_the_sequences_of_the_whole(tmp_path):
    """--shard I/N writes sequences I, I+N, ...; the shards of one folder are, file for file, what
    one unsharded run writes."""
    whole, sharded = tmp_path / "whole", tmp_path / "sharded"
    assert main([*GEN, "--sequences", "2", "--out", str(whole)]) == 0
    assert main([*GEN, "--sequences", "2", "--out", str(sharded), "--shard", "1/2"]) == 0
    want = _files(whole)
    got = _files(sharded)
    assert any(k.startswith("seq_001/") for k in got)
    assert not any(k.startswith("seq_000/") and k.endswith(".png") for k in got)
    assert {k: v for k, v in got.items() if k.startswith("seq_001/")} == \
        {k: v for k, v in want.items() if k.startswith("seq_001/")}
    assert main([*GEN, "--sequences", "2", "--out", str(sharded), "--shard", "0/2"]) == 0
    assert _files(sharded) == want


def test_generate_noise_json_sets_the_noise_model(tmp_path, capsys):
    out = tmp_path / "d"
    assert main([*GEN, "--sequences", "1", "--frames", "1", "--size", "16", "--out", str(out), "--noise", "1",
                 "--noise-json", '{"rgb": {"read_sigma": 7.5}, "depth": {"sigma_z2": 0.005}}']) == 0
    noise = json.loads((out / "dataset.json").read_text())["meta"]["noise"]
    assert noise["rgb"]["read_sigma"] == 7.5 and noise["depth"]["sigma_z2"] == 0.005
    assert noise["severity"] == 1.0


@pytest.mark.parametrize("extra, needle", [
    (["--noise-json", "{rgb: 1}"], "--noise-json is not valid JSON"),
    (["--noise-json", "[1, 2]"], "--noise-json must be a JSON object"),
    (["--noise-json", '{"rgb": {"read_sigmaa": 1}}'], "read_sigmaa"),
    (["--size", "8"], "--size 8 is outside 16..2048"),
    (["--size", "4096"], "--size 4096 is outside 16..2048"),
    (["--fps", "0"], "--fps must be positive"),
    (["--frames", "0"], "--frames, --sequences and --workers must be at least 1"),
    (["--sequences", "0"], "--frames, --sequences and --workers must be at least 1"),
    (["--shard", "2/2"], "shard '2/2': need 0 <= i < n"),
    (["--shard", "half"], "shard 'half' must look like i/n"),
])
def test_generate_refuses_bad_settings_before_writing(tmp_path, capsys, extra, needle):
    out = tmp_path / "d"
    assert main([*GEN, "--sequences", "1", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not out.exists()


# --------------------------------------------------------------------------- experiment


@pytest.mark.slow
def test_experiment_only_data_seed_stand_in_and_resume(tmp_path, monkeypatch):
    """`--only fcn --data-seed 7 --pretrain-sequences 1`: the worlds are generated with data seed 7,
    the ImageNet stand-in on seed 7 + 2000 of both worlds, and it initialises the one run trained
    (ResNet-18: the stand-in is a torchvision ResNet-18 trunk). A run stopped before its
    evaluation (config.yaml, no eval.json) is continued, not trained again."""
    import math

    import torch

    from caml_seg.experiment import PRETRAIN_SEED_OFFSET, DataSpec

    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    out, report = tmp_path / "runs", tmp_path / "results.md"
    args = ["experiment", "--worlds", "indoor", "--seeds", "0", "--only", "fcn", "--extras", "", "--frames", "2",
            "--sequences", "2", "--test-sequences", "0", "--gen-size", "64", "--data-seed", "7", "--pretrain-sequences", "1",
            "--pretrain-epochs", "1", "--out", str(out), "--results", str(report), "--quiet",
            "size=64", "batch_size=4", "progress=false"]
    assert main([*args, "epochs=1"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["rows"] == ["fcn"] and res["settings"]["data_seed"] == 7
    assert list(res["worlds"]["indoor"]["rows"]) == ["fcn"] and len(res["worlds"]["indoor"]["rows"]["fcn"]) == 1
    assert sorted(p.name for p in (out / "indoor" / "seed0").iterdir()) == ["fcn"]
    data = json.loads((tmp_path / "data" / DataSpec("indoor", 2, 2, 64, 7, fps=1.0).name() / "dataset.json")
                      .read_text())
    assert data["meta"]["seed"] == 7
    stand_in_data = [tmp_path / "data" / DataSpec(w, 2, 1, 64, 7 + PRETRAIN_SEED_OFFSET, fps=1.0).name()
                     for w in ("indoor", "outdoor")]
    assert all(json.loads((d / "dataset.json").read_text())["meta"]["seed"] == 2007 for d in stand_in_data)
    stand_in = out / "pretrain" / "rgb.pt"
    assert res["pretrain"]["datasets"] == [str(d) for d in stand_in_data]
    run = out / "indoor" / "seed0" / "fcn"
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["model"]["pretrained"] == str(stand_in) and cfg["model"]["encoder"] == "resnet18"
    # the handoff: Adam moves a weight by at most lr a step, so after a few steps the trunk is the
    # stand-in's to within lr x steps; a trunk not initialised from it is off by far more
    trunk = torch.load(stand_in, weights_only=True)["conv1.weight"]
    student = torch.load(run / "student.pt", weights_only=True)["state_dict"]
    conv1 = next(v for k, v in student.items() if k.endswith("conv1.weight") and v.shape == trunk.shape)
    steps = math.ceil(2 * len(cfg["run"]["split"]["train"]) / 4)
    assert (conv1 - trunk).abs().max() <= cfg["optim"]["lr"] * steps * 1.001
    assert trunk.abs().max() > 100 * cfg["optim"]["lr"] * steps
    # stopped before its evaluation: continued to the new epochs, its first epoch kept as it was
    first = (run / "metrics.jsonl").read_text()
    stand_in_written = stand_in.stat().st_mtime_ns
    (run / "eval.json").unlink()
    assert main([*args, "epochs=2"]) == 0
    lines = (run / "metrics.jsonl").read_text()
    assert lines.startswith(first) and [json.loads(x)["epoch"] for x in lines.splitlines()] == [1, 2]
    assert stand_in.stat().st_mtime_ns == stand_in_written and (run / "eval.json").exists()
    assert len(json.loads((out / "results.json").read_text())["worlds"]["indoor"]["rows"]["fcn"]) == 1


@pytest.mark.parametrize("extra, needle", [
    (["--only", "fcn", "--sweep", "noise=0,1"], "--only restricts the protocol's runs; --sweep runs its own set"),
    (["--only", "fcn,caml_reg"], "runs ['caml_reg'] are not among this experiment's runs"),
    (["--only", ","], "are not among this experiment's runs"),
])
def test_experiment_only_refusals_before_any_work(tmp_path, monkeypatch, capsys, extra, needle):
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    assert main(["experiment", "--extras", "", *extra, "--out", str(tmp_path / "runs"),
                 "--results", str(tmp_path / "r.md")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists() and not (tmp_path / "r.md").exists()


# --------------------------------------------------------------------------- import-coped


def test_import_coped_classes_extrinsics_and_name_through_the_cli(tmp_path):
    """The tiny world as CoPeD bags (every camera at the world origin, identity poses), imported
    with its own class map, another camera extrinsic per robot and a dataset name. The exporter
    writes each body pose as T_world_cam · D⁻¹ (D: the importer's default extrinsic), so a camera
    given the extrinsic D · X comes back at T_world_cam · X = X: the ground camera 0.5 m ahead along
    its optical axis, the drone's 0.2 m to the left of its image (−x)."""
    import numpy as np
    from conftest import toy_world

    from caml_seg.coped import export_bags
    from caml_seg.data import DatasetReader

    src = toy_world(tmp_path / "toy", frames=3, sequences=1, size=32)
    export_bags(src, tmp_path / "bags")
    D = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
    X_ground, X_drone = np.eye(4), np.eye(4)
    X_ground[2, 3], X_drone[0, 3] = 0.5, -0.2
    (tmp_path / "ground.yaml").write_text(yaml.safe_dump({"matrix": (D @ X_ground).tolist()}))
    # D @ X_drone as 7 numbers: translation D[:3, :3] @ (-0.2, 0, 0) = (0, 0.2, 0); D's rotation as
    # the quaternion (x, y, z, w) = (-1/2, 1/2, -1/2, 1/2) (trace 0: w = 1/2, then the off-diagonals)
    (tmp_path / "classes.yaml").write_text("0: ground\n1: facade\n2: crate\n3: human\n")
    out = tmp_path / "imported"
    assert main(["import-coped", "--bags", str(tmp_path / "bags"), "--ground", "wanda", "--aerial", "race1",
                 "--out", str(out), "--labels", str(tmp_path / "bags" / "labels"), "--quiet", "--workers", "1",
                 "--aerial-intrinsics", str(tmp_path / "bags" / "seq_000" / "calib" / "race1_cam1_color.yaml"),
                 "--classes", str(tmp_path / "classes.yaml"), "--name", "house-a",
                 "--ground-extrinsic", str(tmp_path / "ground.yaml"),
                 "--aerial-extrinsic", "0,0.2,0,-0.5,0.5,-0.5,0.5"]) == 0
    info = json.loads((out / "dataset.json").read_text())
    assert info["name"] == "house-a"
    assert [(c["id"], c["name"]) for c in info["classes"]] == [(0, "ground"), (1, "facade"), (2, "crate"),
                                                               (3, "human")]
    got, orig = DatasetReader(out), DatasetReader(src)
    frames = got.frames("seq_000")
    assert len(frames) == 3 and all(set(f["agents"]) == {"wanda", "race1"} for f in frames)
    for f, o in zip(frames, orig.frames("seq_000"), strict=True):
        np.testing.assert_allclose(f["agents"]["wanda"]["T_world_cam"], X_ground, atol=1e-6)
        np.testing.assert_allclose(f["agents"]["race1"]["T_world_cam"], X_drone, atol=1e-6)
        np.testing.assert_array_equal(got.load("seq_000", f, "wanda", "label"),
                                      orig.load("seq_000", o, "ground", "label"))

"""Training end to end on the tiny two-robot world: every variant learns, runs are complete,
configs are strict, and a two-robot student still works on the ground robot alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from caml_seg.cli import main
from caml_seg.data.torch_dataset import SegmentationDataset, collate
from caml_seg.models import VARIANTS, build_model, load_checkpoint, stages_of
from caml_seg.models.losses import cross_entropy
from caml_seg.models.metrics import ConfusionMatrix
from caml_seg.training.config import GROUPS, preset_config, to_dict

# ``runs`` (conftest.py): each variant trained once per test session on the tiny encoder,
# ``runs.epochs`` epochs per stage, shared with the other test files


def majority_baseline_miou(data, train_seqs, val_seqs):
    """mIoU of predicting the most frequent training class everywhere, counted by hand."""
    def labels(seqs):
        ds = SegmentationDataset(data, sequences=seqs, size=64, roles=("ground",), modalities=("rgb",))
        lab = np.stack([ds[i]["label"].numpy() for i in range(len(ds))])
        return lab[lab != 255]
    train, val = labels(train_seqs), labels(val_seqs)
    majority = np.bincount(train).argmax()
    present = np.unique(val)
    # predicting one class everywhere: its IoU is its share of the pixels, every other class 0
    return float(np.mean(val == majority)) / len(present)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_trains_and_beats_the_majority_baseline(variant, runs, tiny_dataset):
    run = runs(variant)
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    split = cfg["run"]["split"]
    baseline = majority_baseline_miou(tiny_dataset, split["train"], split["val"])
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    for stage in stages_of(variant):
        best = max(x["val_miou"] for x in lines if x["stage"] == stage)
        assert best > baseline + 0.2, (stage, best, baseline)
        assert [x["epoch"] for x in lines if x["stage"] == stage] == list(range(1, runs.epochs + 1))
    result = json.loads((run / "eval.json").read_text())
    assert result["miou"] > baseline + 0.2
    assert result["variant"] == variant and result["classes"] == ["floor", "wall", "box", "person"]


def test_run_folder_is_complete_and_checkpoints_load_safely(runs):
    run = runs("caml")
    for name in ("config.yaml", "teacher.pt", "student.pt", "metrics.jsonl", "eval.json"):
        assert (run / name).is_file(), name
    for name in ("teacher.pt", "student.pt", "teacher_last.pt", "student_last.pt"):
        ckpt = torch.load(run / name, map_location="cpu", weights_only=True)
        assert ckpt["format"] == "caml-seg-checkpoint" and ckpt["size"] == 64
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    defaults = to_dict(preset_config("default"))
    assert set(defaults) <= set(cfg) and all(set(defaults[g]) <= set(cfg[g]) for g in GROUPS)  # every setting, resolved
    assert cfg["optim"]["epochs"] == runs.epochs and cfg["data"]["size"] == 64 and cfg["model"]["variant"] == "caml"
    split = cfg["run"]["split"]
    assert split["by"] == "sequence" and split["val"] == ["seq_002"]
    assert not set(split["train"]) & set(split["val"])
    # the loading API others use: a run folder gives its deployed student
    model, info = load_checkpoint(run)
    assert info["variant"] == "caml" and info["stage"] == "student" and info["size"] == 64
    assert info["inputs"] == [("ground", "rgb"), ("aerial", "rgb")]
    assert [c["name"] for c in info["classes"]] == ["floor", "wall", "box", "person"]
    ds = SegmentationDataset(cfg["data"]["path"], sequences=["seq_002"], size=64)
    b = collate([ds[0], ds[1]])
    with torch.no_grad():
        assert model(b["inputs"], b["present"]).shape == (2, 4, 64, 64)


def test_two_robot_student_evaluates_on_the_ground_robot_alone(runs, tiny_dataset, tmp_path):
    import shutil

    import cv2

    run = runs("caml")
    split = yaml.safe_load((run / "config.yaml").read_text())["run"]["split"]
    # evaluated on all three sequences: the majority class of the training ones, predicted on all
    baseline = majority_baseline_miou(tiny_dataset, split["train"], ["seq_000", "seq_001", "seq_002"])

    def evaluate(name, *argv, data=tiny_dataset):
        assert main(["eval", str(argv[0]) if argv else str(run), "--data", str(data), *argv[1:],
                     "--json", str(tmp_path / name), "--quiet"]) == 0
        return json.loads((tmp_path / name).read_text())

    b, a = evaluate("both.json"), evaluate("alone.json", run, "--agents", "ground")
    assert a["agents"] == ["ground"] and a["modalities"] == ["rgb"] and b["agents"] == ["ground", "aerial"]
    assert a["miou"] > baseline + 0.2 and b["miou"] > baseline + 0.2 and len(a["iou"]) == 4
    # what the drone sends is what --agents ground leaves out: with the drone's images replaced by
    # noise, the ground-alone figures stay the same to the last pixel and the two-robot ones change
    noisy = tmp_path / "noisy-drone"
    shutil.copytree(tiny_dataset, noisy)
    rng = np.random.default_rng(0)
    for png in noisy.glob("seq_*/drone/rgb/*.png"):
        assert cv2.imwrite(str(png), rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    assert evaluate("alone-noisy.json", run, "--agents", "ground", data=noisy)["iou"] == a["iou"]
    assert evaluate("both-noisy.json", data=noisy)["aacc"] != b["aacc"]
    # agent names work as well as roles, and the ego robot cannot be left out
    assert evaluate("names.json", run, "--agents", "ground,drone")["iou"] == b["iou"]
    assert main(["eval", str(run), "--data", str(tiny_dataset), "--agents", "drone", "--quiet"]) == 2
    assert main(["eval", str(run), "--data", str(tiny_dataset), "--modalities", "depth", "--quiet"]) == 2
    # the teacher, given only RGB, runs too (depth marked absent), and still segments
    t = evaluate("t.json", run / "teacher.pt", "--modalities", "rgb")
    assert t["stage"] == "teacher" and t["modalities"] == ["rgb"] and t["miou"] > baseline + 0.2


def test_a_model_overfits_eight_frames(tiny_dataset):
    torch.manual_seed(0)
    ds = SegmentationDataset(tiny_dataset, sequences=["seq_000"], size=64, roles=("ground",), modalities=("rgb",))
    b = collate([ds[i] for i in range(8)])
    model = build_model("fcn", "student", ds.num_classes, decoder="fcn4s")
    # at lr 3e-3 it is at 0.96 after 60 steps (0.95 after 80 at 1e-3; a step is 0.3 s of CPU)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(60):
        loss = cross_entropy(model(b["inputs"], b["present"]), b["label"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    cm = ConfusionMatrix(ds.num_classes)
    with torch.no_grad():
        cm.update(model(b["inputs"], b["present"]), b["label"])
    assert cm.compute()["miou"] >= 0.9


def test_unknown_key_and_bad_values_exit_2_naming_the_key(tiny_dataset, tmp_path, capsys):
    args = ["train", "--variant", "fcn", "--data", str(tiny_dataset), "--out", str(tmp_path / "r")]
    assert main([*args, "epohcs=3"]) == 2
    assert "epohcs" in capsys.readouterr().err
    assert main([*args, "lr=fast"]) == 2
    assert "lr" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("batch_size: 4\nlearning_rate: 0.1\n")
    assert main([*args, "--config", str(bad)]) == 2
    assert "learning_rate" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_config_file_resume_and_teacher_reuse(runs, tiny_dataset, tmp_path):
    cfg = tmp_path / "c.yaml"
    # the tiny encoder: this test is about configs, resume and teacher reuse, not about the model
    cfg.write_text("epochs: 1\nbatch_size: 8\nsize: 64\nworkers: 0\nprogress: false\nencoder: tiny\n")
    out = tmp_path / "fcn"
    base = ["train", "--variant", "fcn", "--data", str(tiny_dataset), "--out", str(out), "--config", str(cfg)]
    assert main(base) == 0
    assert main(base) == 2  # a non-empty run folder is never overwritten
    assert main(["train", "--out", str(out), "--resume", "epochs=2"]) == 0
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [1, 2]
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["optim"]["epochs"] == 2 and saved["optim"]["batch_size"] == 8  # the file's settings, then the override
    # a student distilled from an existing teacher: only the student stage runs
    teacher = runs("aml") / "teacher.pt"
    s_out = tmp_path / "aml-student"
    assert main(["train", "--variant", "aml", "--data", str(tiny_dataset), "--out", str(s_out), "--teacher",
                 str(teacher), "--config", str(cfg)]) == 0
    lines = [json.loads(x) for x in (s_out / "metrics.jsonl").read_text().splitlines()]
    assert {x["stage"] for x in lines} == {"student"} and (s_out / "teacher.pt").is_file()
    assert main(["train", "--variant", "caml", "--data", str(tiny_dataset), "--out", str(tmp_path / "x"),
                 "--teacher", str(teacher), "--config", str(cfg)]) == 2  # an aml teacher cannot teach caml


def test_augmentation_flips_images_and_label_together():
    from caml_seg.data.augment import augment

    b, s = 8, 16
    label = torch.arange(s).repeat(b, s, 1)  # label = column index
    depth = label[:, None].float() + 1.0  # depth = column + 1
    rgb = torch.zeros(b, 3, s, s)
    batch = {"inputs": {"ground": {"rgb": rgb, "depth": depth}, "aerial": {"rgb": rgb, "depth": depth.clone()}},
             "present": {}, "label": label}
    out = augment(batch, torch.Generator().manual_seed(0))
    flipped = out["label"][:, 0, 0] == s - 1
    assert 0 < int(flipped.sum()) < b  # some samples mirrored, some not
    for i in range(b):
        expect = label[i].flip(-1) if flipped[i] else label[i]
        assert torch.equal(out["label"][i], expect)
        for role in ("ground", "aerial"):
            assert torch.equal(out["inputs"][role]["depth"][i, 0], expect.float() + 1.0)  # depth: only mirrored
    gains = out["inputs"]["ground"]["rgb"].flatten(1)
    assert torch.all(gains.std(dim=1) < 1e-6)  # a constant image stays constant: jitter is gain and shift
    assert torch.all(gains.abs().amax(dim=1) <= 0.2 + 1e-6)

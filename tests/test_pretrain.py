"""The ImageNet stand-in (caml-seg pretrain): what it reads, that it runs through the training engine
with training's settings, what it learns, and that training loads it."""

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
import yaml

from caml_seg.cli import main
from caml_seg.core import precision
from caml_seg.core.errors import DataError, UsageError
from caml_seg.data.views import VIEW, ViewDataset
from caml_seg.models import build_model
from caml_seg.training.config import flatten
from caml_seg.training.engine import Stage
from caml_seg.training.pretrain import VIEWS, pretrain, pretrain_config, pretrain_defaults


def _png(root, seq, agent, kind, index):
    return cv2.imread(str(root / seq / agent / kind / f"{index:06d}.png"), cv2.IMREAD_UNCHANGED)


def test_views_are_every_labelled_image_of_each_robot(drone_labelled_dataset, tiny_dataset):
    # hand count: 3 sequences x 8 frames, each robot labelled -> 24 per view
    views = ViewDataset([drone_labelled_dataset], "rgb", ["ground", "aerial"], 64)
    assert len(views) == 48 and views.class_names[:2] == ["floor", "wall"]
    agents = [s["meta"]["sequence"].rsplit("/", 1)[1] for s in (views[i] for i in range(len(views)))]
    assert agents.count("ground") == 24 and agents.count("drone") == 24
    # each image with its own robot's labels, as the PNGs hold them (read here by OpenCV)
    for i in (0, 1, 47):
        sample = views[i]
        _, seq, agent = sample["meta"]["sequence"].split("/")
        index = sample["meta"]["index"]
        assert sample["inputs"][VIEW]["rgb"].shape == (3, 64, 64) and bool(sample["present"][VIEW]["rgb"])
        assert torch.equal(sample["label"], torch.from_numpy(_png(drone_labelled_dataset, seq, agent, "label", index)
                                                              .astype(np.int64)))
        # RGB ImageNet-normalised: undoing it gives the PNG's pixels back
        rgb = _png(drone_labelled_dataset, seq, agent, "rgb", index)[..., ::-1]
        mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
        back = (sample["inputs"][VIEW]["rgb"].numpy().transpose(1, 2, 0) * std + mean) * 255
        assert np.abs(back - rgb).max() < 0.01
    # the ground robot's labels ignore their top two rows (conftest), the drone's do not
    ground = [views[i]["label"] for i in range(len(views)) if agents[i] == "ground"]
    aerial = [views[i]["label"] for i in range(len(views)) if agents[i] == "drone"]
    assert all((y[:2] == 255).all() for y in ground) and not any((y[:2] == 255).any() for y in aerial)
    # the drone's view is the ground layout rotated (conftest): its labels have the wall on the left
    assert (torch.stack(aerial)[:, :, :5] == 1).float().mean() > 0.9
    # depth in metres, from the PNG's millimetres; resized to 48² for the ground view alone
    depth = ViewDataset([drone_labelled_dataset], "depth", ["ground"], 64)
    sample = depth[5]
    _, seq, agent = sample["meta"]["sequence"].split("/")
    mm = _png(drone_labelled_dataset, seq, agent, "depth", sample["meta"]["index"])
    assert np.allclose(sample["inputs"][VIEW]["depth"][0].numpy(), mm / 1000.0, atol=1e-6)
    small = ViewDataset([drone_labelled_dataset], "depth", ["ground"], 48)
    assert len(small) == 24 and small.raw(0)["depth"].shape == (48, 48) and small.raw(0)["depth"].dtype == np.uint16
    # the plain tiny world has no drone labels: only the ground robot's images count
    assert len(ViewDataset([tiny_dataset], "rgb", ["ground", "aerial"], 64)) == 24


def test_pretrained_trunks_load_into_every_encoder_of_their_modality(drone_labelled_dataset, tmp_path):
    rgb, depth = tmp_path / "rgb.pt", tmp_path / "depth.pt"
    # the RGB trunk is checked to learn (3 epochs); of the depth trunk only its file and loading are
    for modality, path, epochs in (("rgb", rgb, 3), ("depth", depth, 1)):
        assert main(["pretrain", "--data", str(drone_labelled_dataset), "--out", str(path), "--modality", modality,
                     "--size", "64", "--epochs", str(epochs), "--batch-size", "8", "--quiet"]) == 0
    record = json.loads((tmp_path / "rgb.pt.json").read_text())
    assert record["images"] == 48 and record["views"] == ["ground", "aerial"]
    # what the experiment's stand-in compares to reuse a file (protocol.pretrain_stand_in)
    assert {k: record[k] for k in ("datasets", "size", "epochs", "modality")} == {
        "datasets": [str(drone_labelled_dataset)], "size": 64, "epochs": 3, "modality": "rgb"}
    assert record["config"]["optim"]["batch_size"] == 8 and len(record["loss"]) == 3
    # it learns on its own data: with median-frequency weights (w_c ∝ 1 / f_c) the weighted pixel
    # classes are uniform, so no constant prediction does better than ln(4) over the 4 classes
    assert record["loss"][-1] < record["loss"][0] and record["loss"][-1] < 0.8 * math.log(4)
    saved = {"rgb": torch.load(rgb, weights_only=True), "depth": torch.load(depth, weights_only=True)}
    assert "conv1.weight" in saved["rgb"] and "fc.weight" not in saved["rgb"]  # torchvision layout, no fc
    assert saved["depth"]["conv1.weight"].shape == (64, 1, 7, 7)
    # torchvision's own ResNet-18 takes the file as its state dict, all but the classifier it adds
    import torchvision

    missing, unexpected = torchvision.models.resnet18().load_state_dict(saved["rgb"], strict=False)
    assert sorted(missing) == ["fc.bias", "fc.weight"] and unexpected == []
    model = build_model("caml", "teacher", 4, pretrained=rgb, pretrained_depth=depth)
    for key, enc in model.encoders.items():
        want = saved["depth" if key.endswith("depth") else "rgb"]
        for name, value in enc.state_dict().items():
            assert torch.equal(value, want[name]), (key, name)
    # the RGB stand-in alone: depth trunks get its conv1's RGB mean (ImageNet practice)
    model = build_model("aml", "teacher", 4, pretrained=rgb)
    assert torch.allclose(model.encoders["ground_depth"].conv1.weight, saved["rgb"]["conv1.weight"].mean(1, keepdim=True))
    # a depth trunk cannot initialise an RGB one
    with pytest.raises(DataError, match="cannot adapt conv1 with 1 channels to 3"):
        build_model("fcn", "student", 4, pretrained=depth)


@pytest.fixture
def stage_seen():
    """What the training engine's Stage looked like at every optimisation step (Stage.callbacks)."""
    seen = []

    def hook(stage, event, **info):
        if event == "step":
            seen.append({"stage": stage, "name": stage.name, "steps": info["steps"], "dtype": stage.amp_dtype,
                         "channels_last": stage.channels_last, "device": stage.device, "batch": stage.cfg.optim.batch_size,
                         "threads": torch.get_num_threads(), "lr": stage.optimizer.param_groups[0]["lr"]})

    Stage.callbacks.append(hook)
    threads = torch.get_num_threads()
    yield seen
    Stage.callbacks.remove(hook)
    torch.set_num_threads(threads)


def test_pretraining_runs_the_training_engine_with_its_settings(drone_labelled_dataset, tmp_path, stage_seen):
    out = tmp_path / "rgb.pt"
    # key=value overrides as training takes them (one of them given among --data's folders)
    args = ["pretrain", "--data", str(drone_labelled_dataset), "encoder=tiny", "--out", str(out), "--size", "64",
            "--epochs", "2", "--batch-size", "8", "--quiet", "lr=0.01", "device=cpu", "amp=false"]
    assert main(args) == 0
    # training's Stage ran every step: 48 images in batches of 8 -> 6 steps an epoch, 2 epochs
    assert [s["steps"] for s in stage_seen] == list(range(1, 13))
    stage = stage_seen[0]["stage"]
    assert isinstance(stage, Stage) and stage.name == "pretrain"
    # ... its loop, step, loss and optimiser are training's own, not replaced
    for method in ("train_epoch", "step", "loss"):
        assert getattr(type(stage), method) is getattr(Stage, method), method
    assert stage_seen[0]["device"] == torch.device("cpu") and stage_seen[0]["batch"] == 8
    # amp=false: fp32, and then no channels_last on a CPU (caml_seg.core.precision's rule, training's)
    assert stage_seen[0]["dtype"] is None and stage_seen[0]["channels_last"] is False
    # the cosine schedule of training steps per epoch: epoch 2 of 2 at lr/2
    assert [s["lr"] for s in stage_seen[::6]] == pytest.approx([0.01, 0.005])
    record = json.loads((tmp_path / "rgb.pt.json").read_text())
    assert record["config"]["model"]["encoder"] == "tiny" and record["precision"] == "fp32"
    assert record["device"] == "cpu"

    # the old flags are aliases of the config keys; amp=true decides as training's stage does
    stage_seen.clear()
    assert main([*args[:-1], "--no-amp", "--threads", "1"]) == 0
    assert stage_seen[0]["dtype"] is None and stage_seen[0]["threads"] == 1
    stage_seen.clear()
    assert main([*args[:-1], "amp=true"]) == 0
    want = precision.autocast_dtype(torch.device("cpu"), True)
    assert stage_seen[0]["dtype"] == want and stage_seen[0]["channels_last"] == (want == torch.bfloat16)

    # the library call the experiment's stand-in makes (protocol.pretrain_stand_in), settings by name
    stage_seen.clear()
    got = pretrain([drone_labelled_dataset], tmp_path / "lib.pt", modality="rgb", views=VIEWS, size=64, epochs=1,
                   progress=False, overrides=["encoder=tiny", "batch_size=16"])
    assert got["epochs"] == 1 and got["size"] == 64 and len(stage_seen) == 3  # 48 / 16


def test_pretrain_config_is_a_training_config_with_its_own_layer(tmp_path, capsys):
    from importlib import resources

    layer = yaml.safe_load(resources.files("caml_seg.configs").joinpath("pretrain.yaml").read_text())
    default = yaml.safe_load(resources.files("caml_seg.configs").joinpath("default.yaml").read_text())
    cfg = pretrain_config()
    assert (cfg.optim.epochs, cfg.optim.batch_size, cfg.model.decoder) == (layer["epochs"], layer["batch_size"],
                                                                           layer["decoder"])
    assert cfg.optim.lr == default["optim"]["lr"] and cfg.data.size == default["data"]["size"]  # training's
    # what the command's help shows (read without importing torch) is what a run resolves
    assert flatten(pretrain_defaults()) == flatten(cfg)
    code = ("import sys, argparse; from caml_seg.commands import pretrain; "
            "pretrain.register(argparse.ArgumentParser().add_subparsers()); print('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
    # options over the layer, key=value over options, as in caml-seg train
    assert pretrain_config({"epochs": 3}).optim.epochs == 3
    assert pretrain_config({"epochs": 3}, ["optim.epochs=5"]).optim.epochs == 5
    with pytest.raises(UsageError, match="must be at least 1"):
        pretrain_config(overrides=["epochs=0"])
    # a key pretraining does not read is an error, not ignored; an unknown key is one too
    with pytest.raises(UsageError, match="teacher_epochs has no effect on pretraining"):
        pretrain_config(overrides=["teacher_epochs=2"])
    assert main(["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "x.pt"), "bogus=1"]) == 2
    assert "bogus" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()


def test_pretraining_on_mismatched_class_tables_names_the_file(drone_labelled_dataset, tmp_path, capsys):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(drone_labelled_dataset, other)
    info = json.loads((other / "dataset.json").read_text())
    info["classes"][0]["name"] = "ground"
    (other / "dataset.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="class table") as err:
        ViewDataset([drone_labelled_dataset, other], "rgb", ["ground"], 64)
    assert str(other / "dataset.json") in str(err.value)
    out = tmp_path / "rgb.pt"
    assert main(["pretrain", "--data", str(drone_labelled_dataset), str(other), "--out", str(out), "--quiet"]) == 2
    assert str(other / "dataset.json") in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "rgb.pt.json").exists()  # nothing half-written

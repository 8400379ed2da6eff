"""``encoder_weights=imagenet``: torchvision's ImageNet ResNet-18 weights, read through torchvision's
own weight API from its cache, ``$TORCH_HOME/hub/checkpoints/resnet18-f37072fd.pth``.

Offline: the cache file is written by the test, with torchvision's key names and shapes (random
values), and every download goes to a proxy on a local port that refuses connections, so that a
test that reached for the network fails at once instead of downloading or waiting."""

from __future__ import annotations

import json
import socket

import pytest
import torch
import torchvision

from caml_seg.cli import main
from caml_seg.core.errors import DataError, UsageError
from caml_seg.models import build_model, load_checkpoint

#: the file name torchvision's ResNet18_Weights.IMAGENET1K_V1 has in its cache (the last part of its URL)
CACHE_NAME = "resnet18-f37072fd.pth"


@pytest.fixture
def offline(monkeypatch):
    """No network: every http(s) request goes to a local port bound but not listening (refused)."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    proxy = f"http://127.0.0.1:{sock.getsockname()[1]}"
    for var in ("http_proxy", "https_proxy", "HTTP_PROXY", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.setenv(var, proxy)
    for var in ("no_proxy", "NO_PROXY"):
        monkeypatch.delenv(var, raising=False)
    # urllib's default opener reads the proxies when it is first built: build it again, under these
    import urllib.request

    monkeypatch.setattr(urllib.request, "_opener", None)
    yield proxy
    sock.close()


@pytest.fixture
def torch_home(tmp_path, monkeypatch, offline):
    home = tmp_path / "torch-home"
    monkeypatch.setenv("TORCH_HOME", str(home))
    return home


def write_cache(torch_home, seed: int = 3) -> dict:
    """torchvision's ResNet-18 state dict (random weights of ``seed``) at the cache file's place."""
    torch.manual_seed(seed)
    state = torchvision.models.resnet18(weights=None).state_dict()
    folder = torch_home / "hub" / "checkpoints"
    folder.mkdir(parents=True)
    torch.save(state, folder / CACHE_NAME)
    return state


def assert_trunk_is(encoder, state, depth: bool, atol: float = 0.0):
    own = encoder.state_dict()
    assert set(own) == set(state) - {"fc.weight", "fc.bias"}
    for key, value in own.items():
        want = state[key].mean(dim=1, keepdim=True) if depth and key == "conv1.weight" else state[key]
        if key.endswith("num_batches_tracked") or (atol and ("running_" in key)):
            continue  # (training moves the BatchNorm statistics)
        assert value.shape == want.shape, key
        assert torch.allclose(value, want, rtol=0.0, atol=atol), key


def test_the_cached_imagenet_weights_arrive_in_every_encoder_of_their_modality(torch_home):
    state = write_cache(torch_home)
    for stage in ("teacher", "student"):
        model = build_model("caml", stage, 5, encoder_weights="imagenet")
        assert len(model.inputs) == (4 if stage == "teacher" else 2)
        for role, modality in model.inputs:
            assert_trunk_is(model.encoders[f"{role}_{modality}"], state, depth=modality == "depth")
    # against the file read back by torch itself: a depth conv1 is the mean of the RGB filters
    file = torch.load(torch_home / "hub" / "checkpoints" / CACHE_NAME, weights_only=True)
    model = build_model("aml", "teacher", 5, encoder_weights="imagenet")
    assert torch.equal(model.encoders["ground_depth"].conv1.weight[5, 0],
                       (file["conv1.weight"][5, 0] + file["conv1.weight"][5, 1] + file["conv1.weight"][5, 2]) / 3)
    # without the key the trunks are random: the comparison above can fail
    assert not torch.equal(build_model("aml", "teacher", 5).encoders["ground_rgb"].conv1.weight, file["conv1.weight"])


def test_pretrained_depth_still_replaces_them_in_the_depth_encoders(torch_home, tmp_path):
    state = write_cache(torch_home, seed=3)
    torch.manual_seed(4)
    depth_state = torchvision.models.resnet18(weights=None).state_dict()
    depth_state["conv1.weight"] = depth_state["conv1.weight"][:, :1].clone()  # a one-channel depth trunk
    torch.save(depth_state, tmp_path / "depth.pt")
    model = build_model("aml", "teacher", 5, encoder_weights="imagenet", pretrained_depth=tmp_path / "depth.pt")
    assert_trunk_is(model.encoders["ground_rgb"], state, depth=False)
    assert torch.equal(model.encoders["ground_depth"].conv1.weight, depth_state["conv1.weight"])
    assert torch.equal(model.encoders["ground_depth"].layer4[1].bn2.weight, depth_state["layer4.1.bn2.weight"])


def test_contradictions_and_other_encoders_are_usage_errors(torch_home, tmp_path):
    write_cache(torch_home)
    with pytest.raises(UsageError, match="give one of them"):
        build_model("fcn", "student", 5, encoder_weights="imagenet", pretrained=tmp_path / "w.pth")
    with pytest.raises(UsageError, match="encoder='tiny' cannot take them"):
        build_model("fcn", "student", 5, encoder_weights="imagenet", encoder="tiny")
    with pytest.raises(UsageError, match="null .random initialisation. or imagenet"):
        build_model("fcn", "student", 5, encoder_weights="imagenet1k")


def test_a_damaged_cached_file_is_named(torch_home):
    folder = torch_home / "hub" / "checkpoints"
    folder.mkdir(parents=True)
    (folder / CACHE_NAME).write_bytes(b"not a zip archive")
    with pytest.raises(DataError, match="cannot be read as torchvision's ResNet18_Weights.IMAGENET1K_V1") as err:
        build_model("fcn", "student", 5, encoder_weights="imagenet")
    assert err.value.path == folder / CACHE_NAME


def test_offline_without_the_cached_file_train_exits_2_naming_the_file_and_its_folder(torch_home, tmp_path,
                                                                                      tiny_dataset, capsys):
    run = tmp_path / "run"
    assert main(["train", "--variant", "caml", "--data", str(tiny_dataset), "--out", str(run),
                 "encoder_weights=imagenet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    folder = torch_home / "hub" / "checkpoints"
    assert f"{folder / CACHE_NAME}: not there" in err
    assert f"Put the file {CACHE_NAME} in the folder {folder}:" in err
    assert "Connection refused" in err  # the download was tried, through the refusing proxy
    assert not run.exists()  # nothing was started
    assert not folder.exists() or not any(folder.iterdir())  # no partial download left behind


def test_train_with_the_cached_file_starts_from_it(torch_home, tmp_path, tiny_dataset):
    """`caml-seg train ... encoder_weights=imagenet` with no other step: at a learning rate of 1e-12
    the trained trunks are still the cached file's weights (to 1e-9; random trunks differ by ~1e-2)."""
    state = write_cache(torch_home)
    run = tmp_path / "aml"
    assert main(["train", "--variant", "aml", "--data", str(tiny_dataset), "--out", str(run),
                 "encoder_weights=imagenet", "epochs=1", "size=32", "batch_size=8", "lr=1e-12", "workers=0",
                 "progress=false", "checkpoint_minutes=0"]) == 0
    teacher, _ = load_checkpoint(run / "teacher.pt", torch.device("cpu"))
    student, _ = load_checkpoint(run / "student.pt", torch.device("cpu"))
    assert_trunk_is(teacher.encoders["ground_rgb"], state, depth=False, atol=1e-9)
    assert_trunk_is(teacher.encoders["ground_depth"], state, depth=True, atol=1e-9)
    assert_trunk_is(student.encoders["ground_rgb"], state, depth=False, atol=1e-9)
    import yaml

    assert yaml.safe_load((run / "config.yaml").read_text())["model"]["encoder_weights"] == "imagenet"


def test_an_imagenet_experiment_offline_stops_before_generating_anything(torch_home, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    args = ["experiment", "--worlds", "indoor", "--seeds", "0", "--out", str(tmp_path / "runs"),
            "--results", str(tmp_path / "r.md"), "--quiet", "--init", "imagenet"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{torch_home / 'hub' / 'checkpoints' / CACHE_NAME}: not there" in err and "Traceback" not in err
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()
    # the start is --init's alone, and a stand-in needs worlds to be pretrained on
    assert main([*args[:-2], "encoder_weights=imagenet"]) == 2
    assert "as --init says" in capsys.readouterr().err
    assert main([*args[:-2], "--init", "standin", "--pretrain-sequences", "0"]) == 2
    assert "--init standin needs --pretrain-sequences above 0" in capsys.readouterr().err


def test_an_imagenet_experiment_starts_every_run_from_them_and_says_so(torch_home, tmp_path, monkeypatch):
    state = write_cache(torch_home)
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    out, report = tmp_path / "runs", tmp_path / "results.md"
    assert main(["experiment", "--worlds", "indoor", "--seeds", "0", "--frames", "4", "--sequences", "2",
                 "--test-sequences", "0", "--gen-size", "32", "--out", str(out), "--results", str(report), "--quiet",
                 "--init", "imagenet", "--extras", "", "--only", "fcn",
                 "epochs=1", "size=32", "batch_size=4", "lr=1e-12", "progress=false", "checkpoint_minutes=0"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["settings"]["init"] == "imagenet" and res["settings"]["pretrain_sequences"] == 0
    assert res["imagenet"] == {"torchvision": "ResNet18_Weights.IMAGENET1K_V1",
                               "file": str(torch_home / "hub" / "checkpoints" / CACHE_NAME)}
    assert not (out / "pretrain").exists()  # no stand-in was trained
    fcn, _ = load_checkpoint(out / "indoor" / "seed0" / "fcn" / "student.pt", torch.device("cpu"))
    assert_trunk_is(fcn.encoders["ground_rgb"], state, depth=False, atol=1e-9)
    assert "Start: every trunk from torchvision's ImageNet weights (`ResNet18_Weights.IMAGENET1K_V1`" \
        in report.read_text()


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_every_run_starts_as_init_says_whatever_the_preset(preset):
    """The settings each run of the protocol is trained with, resolved as `train_run` resolves them:
    the paper preset's own encoder_weights=imagenet never leaks into a stand-in or a scratch run."""
    from caml_seg.experiment.protocol import RUNS, init_overrides
    from caml_seg.training.train import resolve_config

    for init in ("imagenet", "standin", "scratch"):
        for name, spec in RUNS.items():
            extra = init_overrides(init, spec.pretrained, "stand-in.pt")
            m = resolve_config(preset, None, {"variant": spec.variant}, [*spec.overrides, *extra]).model
            start = "imagenet" if m.encoder_weights else "standin" if m.pretrained else "scratch"
            assert start == (init if spec.pretrained else "scratch"), (preset, init, name)
            assert m.pretrained in (None, "stand-in.pt")

"""Models: parameter counts against the paper, shapes, absent-input masks, depth input, weights."""

from __future__ import annotations

import json
import math

import pytest
import torch
import torchvision

from caml_seg.cli import main
from caml_seg.core.errors import DataError, UsageError
from caml_seg.models import VARIANTS, build_model, count_params, load_checkpoint, save_checkpoint, stages_of
from caml_seg.models.encoders import make_encoder, normalize_depth, stages

ROLES = ("ground", "aerial")


def batch(b=2, size=64, seed=0, present=True):
    g = torch.Generator().manual_seed(seed)
    inputs = {r: {"rgb": torch.randn(b, 3, size, size, generator=g),
                  "depth": torch.rand(b, 1, size, size, generator=g) * 8} for r in ROLES}
    pres = {r: {m: torch.full((b,), present) for m in ("rgb", "depth")} for r in ROLES}
    return inputs, pres


@pytest.mark.parametrize("decoder", ["fcn32s", "fcn4s"])
def test_student_parameter_counts_are_within_5_percent_of_the_paper(decoder):
    # the paper's table: AML 13.5 M, CAML 25.5 M (per-agent RGB encoders, not shared)
    for variant, paper in (("aml", 13.5e6), ("caml", 25.5e6), ("prefusion", 25.5e6)):
        n = count_params(build_model(variant, "student", 14, decoder=decoder))
        assert abs(n - paper) / paper < 0.05, (variant, n)


def test_resnet18_trunk_is_stride_32_with_torchvision_size():
    enc = make_encoder("resnet18", 3).eval()
    ref = torchvision.models.resnet18(weights=None)
    assert count_params(enc) == 11_176_512 == count_params(ref) - ref.fc.weight.numel() - ref.fc.bias.numel()
    # torchvision's parameter names, so torchvision state dicts and older checkpoints load
    assert set(enc.state_dict()) == set(ref.state_dict()) - {"fc.weight", "fc.bias"}
    with torch.no_grad():
        out = stages(enc(torch.zeros(1, 3, 224, 224)))
    assert out["c5"].shape == (1, 512, 7, 7)
    assert out["c4"].shape == (1, 256, 14, 14) and out["c3"].shape == (1, 128, 28, 28)
    depth = make_encoder("resnet18", 1)
    assert depth.conv1.weight.shape == (64, 1, 7, 7) and count_params(depth) == 11_176_512 - 64 * 2 * 49


@pytest.mark.parametrize("encoder", ["resnet34", "mobilenet_v2"])
def test_another_smp_encoder_builds_trains_and_round_trips(encoder, tmp_path):
    # an RGB-D teacher: the encoder for three channels and for depth's one (two trunks; CAML's four
    # are the same two twice, at twice the cost and a 340 MB checkpoint with ResNet-34)
    torch.manual_seed(0)
    model = build_model("aml", "teacher", 5, decoder="fcn4s", encoder=encoder)
    assert model.build_args["encoder"] == encoder and sorted(model.encoders) == ["ground_depth", "ground_rgb"]
    c5 = model.encoders["ground_rgb"].out_channels[-1]
    assert model.decoder.block[0].in_channels == c5 == {"resnet34": 512, "mobilenet_v2": 1280}[encoder]
    inputs, present = batch(b=2, size=64)
    out = model(inputs, present)
    assert out.shape == (2, 5, 64, 64)
    out.square().mean().backward()
    for name in ("ground_rgb", "ground_depth"):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoders[name].parameters()), name
    save_checkpoint({"build": model.build_args, "inputs": [list(x) for x in model.inputs], "classes": [],
                     "size": 64, "state_dict": model.state_dict()}, tmp_path / "m.pt")
    loaded, info = load_checkpoint(tmp_path / "m.pt")
    assert info["build"]["encoder"] == encoder
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values(), strict=True))


def test_unknown_encoder_and_pretrained_with_another_encoder_are_usage_errors(tmp_path):
    with pytest.raises(UsageError, match="unknown encoder 'resnet19'.*resnet18"):
        build_model("fcn", "student", 5, encoder="resnet19")
    with pytest.raises(UsageError, match="ResNet-18"):
        build_model("fcn", "student", 5, encoder="resnet34", pretrained=tmp_path / "w.pth")


def test_a_checkpoint_without_an_encoder_key_loads_as_resnet18(tmp_path):
    torch.manual_seed(0)
    model = build_model("aml", "teacher", 5)
    build = {k: v for k, v in model.build_args.items() if k != "encoder"}  # as caml-seg wrote them before smp
    save_checkpoint({"build": build, "inputs": [list(x) for x in model.inputs], "classes": [], "size": 64,
                     "state_dict": model.state_dict()}, tmp_path / "old.pt")
    loaded, info = load_checkpoint(tmp_path / "old.pt")
    assert loaded.build_args["encoder"] == "resnet18"
    assert torch.equal(loaded.encoders["ground_depth"].conv1.weight, model.encoders["ground_depth"].conv1.weight)


def test_the_test_only_tiny_encoder_runs_every_variant():
    inputs, present = batch(size=64)
    for variant in VARIANTS:
        for stage in stages_of(variant):
            model = build_model(variant, stage, 6, decoder="fcn4s", encoder="tiny")
            assert count_params(model) < 200_000
            out = model(inputs, present)
            assert out.shape == (2, 6, 64, 64)
            out.mean().backward()


def test_teachers_and_students_see_the_documented_inputs():
    for variant, spec in VARIANTS.items():
        for stage in stages_of(variant):
            model = build_model(variant, stage, 5)
            assert model.inputs == spec[stage]
            assert sorted(model.encoders) == sorted(f"{r}_{m}" for r, m in spec[stage])
            assert all(m == "rgb" for _, m in model.inputs) or stage == "teacher"
    assert stages_of("fcn") == ["student"]
    # a teacher is the same code with more encoders: 4 encoders for the collaborative ones
    assert len(build_model("caml", "teacher", 5).encoders) == 4


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_stage_returns_logits_at_input_size(variant):
    inputs, present = batch(size=64)
    for stage in stages_of(variant):
        model = build_model(variant, stage, 6, decoder="fcn4s").eval()
        with torch.no_grad():
            out = model(inputs, present)
        assert out.shape == (2, 6, 64, 64) and torch.isfinite(out).all()


@pytest.mark.parametrize("variant,stage", [("caml", "student"), ("prefusion", "student"),
                                           ("caml", "teacher"), ("prefusion", "teacher")])
def test_an_absent_robot_is_masked_not_read(variant, stage):
    torch.manual_seed(0)
    model = build_model(variant, stage, 5, decoder="fcn4s").eval()
    inputs, present = batch(b=2, seed=1)
    other, _ = batch(b=2, seed=2)
    absent = {**present, "aerial": {m: torch.zeros(2, dtype=torch.bool) for m in ("rgb", "depth")}}
    with torch.no_grad():
        with_aerial = model(inputs, present)
        without = model(inputs, absent)
        # different aerial images make no difference once the aerial robot is marked absent
        without_other = model({**inputs, "aerial": other["aerial"]}, absent)
        # ... and a batch that does not hold the aerial robot at all is the same case
        missing = model({"ground": inputs["ground"]}, {"ground": present["ground"]})
    assert torch.equal(without, without_other)
    assert torch.allclose(without, missing, atol=1e-6)
    assert not torch.allclose(with_aerial, without, atol=1e-4)  # present, it is used


def test_presence_is_per_sample():
    torch.manual_seed(0)
    model = build_model("caml", "student", 5, decoder="fcn4s").eval()
    inputs, present = batch(b=2, seed=3)
    mixed = {**present, "aerial": {m: torch.tensor([True, False]) for m in ("rgb", "depth")}}

    def one(i, aerial):
        sub = {r: {m: x[i:i + 1] for m, x in d.items()} for r, d in inputs.items()}
        p = {r: {m: torch.tensor([aerial or r == "ground"]) for m in ("rgb", "depth")} for r in ROLES}
        return model(sub, p)

    with torch.no_grad():
        out = model(inputs, mixed)
        assert torch.allclose(out[0:1], one(0, True), atol=1e-4)
        assert torch.allclose(out[1:2], one(1, False), atol=1e-4)


def test_depth_absent_in_teacher_is_masked():
    torch.manual_seed(0)
    model = build_model("aml", "teacher", 5).eval()
    inputs, present = batch(b=1, seed=4)
    other, _ = batch(b=1, seed=5)
    no_depth = {"ground": {"rgb": present["ground"]["rgb"], "depth": torch.tensor([False])}}
    with torch.no_grad():
        a = model(inputs, no_depth)
        b = model({"ground": {"rgb": inputs["ground"]["rgb"], "depth": other["ground"]["depth"]}}, no_depth)
        c = model(inputs, present)
    assert torch.equal(a, b) and not torch.allclose(a, c, atol=1e-4)


def test_depth_normalisation_maps_invalid_to_zero_and_is_monotonic():
    d = torch.tensor([0.0, float("nan"), -1.0, float("inf"), 0.1, 1.0, 5.0, 20.0, 100.0])
    x = normalize_depth(d, depth_max=20.0)
    assert x[:4].tolist() == [0.0, 0.0, 0.0, 0.0]
    assert x[4].item() == pytest.approx(math.log(1.1) / math.log(21.0))
    assert x[5].item() == pytest.approx(math.log(2.0) / math.log(21.0))
    assert x[7].item() == pytest.approx(1.0) and x[8].item() == pytest.approx(1.0)  # clamped at depth_max
    assert torch.all(x[4:8].diff() > 0) and x[4] > 0


def test_pretrained_torchvision_weights_load_and_depth_conv1_is_the_rgb_mean(tmp_path):
    torch.manual_seed(7)
    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    model = build_model("aml", "teacher", 5, pretrained=path)
    rgb, depth = model.encoders["ground_rgb"], model.encoders["ground_depth"]
    # the truth is the file: a weight read back from it lands on the same layer of the smp encoder
    file = torch.load(path, weights_only=True)
    assert torch.equal(rgb.layer2[1].conv2.weight, file["layer2.1.conv2.weight"])
    assert torch.equal(depth.conv1.weight, file["conv1.weight"].mean(dim=1, keepdim=True))
    assert torch.equal(rgb.conv1.weight, ref.conv1.weight)
    assert torch.equal(rgb.layer4[1].bn2.running_var, ref.layer4[1].bn2.running_var)
    assert depth.conv1.weight.shape == (64, 1, 7, 7)
    assert torch.allclose(depth.conv1.weight, ref.conv1.weight.mean(dim=1, keepdim=True))
    assert torch.equal(depth.layer3[0].conv1.weight, ref.layer3[0].conv1.weight)
    bad = tmp_path / "bad.pth"
    torch.save({"weight": torch.zeros(1)}, bad)
    with pytest.raises(DataError, match="not a torchvision ResNet-18"):
        build_model("fcn", "student", 5, pretrained=bad)
    with pytest.raises(DataError, match="not found"):
        build_model("fcn", "student", 5, pretrained=tmp_path / "missing.pth")


def test_info_json(capsys):
    assert main(["info", "--variant", "fcn", "--json"]) == 0
    fcn = json.loads(capsys.readouterr().out)
    assert fcn["variant"] == "fcn" and fcn["params"]["teacher"] is None
    assert main(["info", "--variant", "caml", "--json"]) == 0
    caml = json.loads(capsys.readouterr().out)
    assert abs(caml["params"]["student"] - 25.5e6) / 25.5e6 < 0.05
    # the teacher has the student's two RGB trunks and two depth trunks more (ResNet-18 with a
    # one-channel conv1: 11,176,512 - 64·2·7·7 each), and fuses four maps instead of two
    assert caml["params"]["teacher"] - caml["params"]["student"] > 2 * (11_176_512 - 64 * 2 * 7 * 7)
    assert main(["info", "--variant", "prefusion"]) == 0
    assert "teacher" in capsys.readouterr().out

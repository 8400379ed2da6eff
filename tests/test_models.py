"""Models: parameter counts against the paper, shapes, absent-input masks, depth input, weights."""

from __future__ import annotations

import json
import math

import pytest
import torch
import torchvision

from caml_seg.cli import main
from caml_seg.errors import DataError
from caml_seg.models import VARIANTS, build_model, count_params, stages_of
from caml_seg.models.encoders import ResNet18Encoder, normalize_depth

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
    enc = ResNet18Encoder(3).eval()
    assert count_params(enc) == 11_176_512  # torchvision ResNet-18 without its fc layer
    with torch.no_grad():
        out = enc(torch.zeros(1, 3, 224, 224))
    assert out["c5"].shape == (1, 512, 7, 7)
    assert out["c4"].shape == (1, 256, 14, 14) and out["c3"].shape == (1, 128, 28, 28)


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
    assert caml["params"]["teacher"] > caml["params"]["student"]
    assert main(["info", "--variant", "prefusion"]) == 0
    assert "teacher" in capsys.readouterr().out

"""``caml-seg export``: the graphs of every variant agree with PyTorch under onnxruntime, with and
without the drone; model.json describes the graphs (read back with the ``onnx`` library); the
export is atomic; bad input is exit 2."""

from __future__ import annotations

import contextlib
import io
import json
import shutil

import numpy as np
import onnx
import pytest

from caml_seg.cli import main

VARIANTS = ["fcn", "aml", "caml", "prefusion"]


@pytest.fixture(scope="module")
def exports(runs, tmp_path_factory):
    """variant → (its run, its export folder), exported once per module by ``export --check``,
    whose standard output is kept in ``get.printed[variant]``."""
    root = tmp_path_factory.mktemp("exports")
    done = {}

    def get(variant):
        if variant not in done:
            out, printed = root / variant, io.StringIO()
            with contextlib.redirect_stdout(printed):
                assert main(["export", str(runs(variant)), "--out", str(out), "--check"]) == 0
            done[variant] = (runs(variant), out)
            get.printed[variant] = printed.getvalue()
        return done[variant]

    get.printed = {}
    return get


def _graph_io(path):
    g = onnx.load(str(path)).graph
    dims = lambda v: [d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    return [(v.name, dims(v)) for v in g.input], [(v.name, dims(v)) for v in g.output]


@pytest.mark.parametrize("variant", VARIANTS)
def test_onnxruntime_agrees_with_pytorch_with_and_without_the_drone(exports, variant, tiny_dataset):
    from caml_seg.data.format import DatasetReader
    from caml_seg.deploy.check import check_export
    from caml_seg.models import load_checkpoint
    from caml_seg.viz.frames import iter_frames

    run, out = exports(variant)
    two = variant in ("caml", "prefusion")
    assert sorted(p.name for p in out.iterdir()) == sorted(["model.json", "ground.onnx"] + (["drone.onnx"] if two else []))
    model, _ = load_checkpoint(run)
    reader = DatasetReader(tiny_dataset)
    result = check_export(out, model, iter_frames(reader, reader.sequences, size=64))
    assert result["frames"] == 24
    conditions = ["with_drone", "without_drone"] if two else ["without_drone"]
    assert [c for c in ("with_drone", "without_drone") if c in result] == conditions
    for c in conditions:
        r = result[c]
        assert r["pixels"] == 24 * 64 * 64
        assert r["argmax_agreement"] >= 0.999, (c, r)
        assert r["max_abs_logit_diff"] < 1e-3, (c, r)
    # and the command (`export --check`, exit 0) printed the same comparison on the run's validation frames
    printed = exports.printed[variant]
    assert "onnxruntime (CPU) against PyTorch on 8 frame(s) of" in printed
    assert ("with drone: max |logit difference|" in printed) == two
    assert "without drone: max |logit difference|" in printed and "argmax agreement" in printed


def test_the_flag_switches_the_drone_off_in_the_graph(exports, tiny_dataset):
    import torch

    from caml_seg.data.format import DatasetReader
    from caml_seg.deploy.runtime import OnnxPredictor
    from caml_seg.models import load_checkpoint
    from caml_seg.viz.frames import iter_frames, model_batch

    run, out = exports("caml")
    onnx_model = OnnxPredictor(out)
    model, _ = load_checkpoint(run)
    reader = DatasetReader(tiny_dataset)
    frame = next(iter_frames(reader, ["seq_002"], size=64))
    batch = model_batch(frame, 64)
    g, a = batch["inputs"]["ground"]["rgb"].numpy(), batch["inputs"]["aerial"]["rgb"].numpy()
    message = onnx_model.message(a)
    on = onnx_model.ground(g, message)
    off = onnx_model.ground(g, message * 0 + 7.0)  # any message: with the flag off it is not read
    feeds = {"ground_rgb": g, "message": message * 0 + 7.0, "drone_present": np.array([False])}
    np.testing.assert_array_equal(onnx_model.sessions["ground"].run(None, feeds)[0],
                                  onnx_model.ground(g, None))
    with torch.no_grad():
        alone = model({"ground": {"rgb": batch["inputs"]["ground"]["rgb"]}}).numpy()
    np.testing.assert_allclose(onnx_model.ground(g, None), alone, atol=1e-4)
    assert np.abs(on - off).max() > 1e-3  # the drone's message does change the logits when it is there


def test_model_json_describes_the_graphs(exports, tiny_dataset):
    _, out = exports("caml")
    meta = json.loads((out / "model.json").read_text())
    assert meta["input"]["size"] == [64, 64]
    assert meta["input"]["mean"] == [0.485, 0.456, 0.406] and meta["input"]["std"] == [0.229, 0.224, 0.225]
    table = json.loads((tiny_dataset / "dataset.json").read_text())["classes"]
    assert [(c["name"], c["color"]) for c in meta["classes"]] == [(c["name"], c["color"]) for c in table]
    # the tiny encoder's stride-32 map at 64²: 32 channels of 2×2, float32
    assert meta["message"]["shape"] == [1, 32, 2, 2] and meta["message"]["dtype"] == "float32"
    assert meta["message"]["bytes"] == 32 * 2 * 2 * 4
    assert meta["message"]["package_bytes"] == 32 * 2 * 2 * 4 + 7 + 1 + 1 + 4 * 3  # caml_seg.core.comm's header
    for key, file in (("drone", "drone.onnx"), ("ground", "ground.onnx")):
        spec = meta["graphs"][key]
        inputs, outputs = _graph_io(out / file)
        assert spec["file"] == file
        assert [(x["name"], x["shape"]) for x in spec["inputs"]] == inputs
        assert [(x["name"], x["shape"]) for x in spec["outputs"]] == outputs
    assert [x["name"] for x in meta["graphs"]["ground"]["inputs"]] == ["ground_rgb", "message", "drone_present"]
    assert meta["graphs"]["ground"]["outputs"][0]["shape"] == [1, 4, 64, 64]
    opsets = {o.domain: o.version for o in onnx.load(str(out / "ground.onnx")).opset_import}
    assert meta["opset"] == opsets.get("", opsets.get("ai.onnx")) == 18


def test_the_onnx_predictor_gives_the_python_predictors_labels(exports, tiny_dataset):
    from test_deploy import frames

    from caml_seg import Predictor
    from caml_seg.deploy.runtime import OnnxPredictor

    run, out = exports("caml")
    torch_side, onnx_side = Predictor.from_run(run, device="cpu", amp=False), OnnxPredictor(out)
    assert onnx_side.classes == torch_side.classes and onnx_side.uses_drone
    (g, a), (g2, a2) = frames(tiny_dataset, 2)
    ground = np.stack([g[:40], g2[:40]])  # 40×64, letterboxed by both
    for drone in (None, np.stack([a, a2])):
        ref, got = torch_side.predict(ground, drone), onnx_side.predict(ground, drone)
        assert got.shape == (2, 40, 64) and (ref == got).mean() >= 0.999
    with pytest.raises(ValueError, match="expected dtype uint8"):
        onnx_side.predict(g.astype(np.float32))


def test_an_export_replaces_an_earlier_one_whole_and_refuses_another_folder(exports, runs, tmp_path, capsys):
    out = tmp_path / "exp"
    shutil.copytree(exports("caml")[1], out)  # an earlier export of the caml pair
    assert sorted(p.name for p in out.iterdir()) == ["drone.onnx", "ground.onnx", "model.json"]
    assert main(["export", str(runs("fcn")), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["ground.onnx", "model.json"]  # the caml pair is gone
    assert json.loads((out / "model.json").read_text())["variant"] == "fcn"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exp"]  # no temporary folder left beside it
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    capsys.readouterr()
    assert main(["export", str(runs("fcn")), "--out", str(other)]) == 2
    assert "exists and is not an export folder" in capsys.readouterr().err
    assert sorted(p.name for p in other.iterdir()) == ["keep.txt"]


def test_a_run_folder_without_a_checkpoint_is_exit_2(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("run: {}\n")
    assert main(["export", str(run), "--out", str(tmp_path / "exp")]) == 2
    err = capsys.readouterr().err
    assert f"{run}: is a run without a student.pt yet" in err and "Traceback" not in err
    assert not (tmp_path / "exp").exists()


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m["graphs"]["ground"]["inputs"][0].update(name="rgb"), "does not match ground.onnx: it says its inputs"),
    (lambda m: m["graphs"]["drone"]["outputs"][0].update(shape=[1, 32, 4, 4]), "does not match drone.onnx"),
    (lambda m: m["input"].update(size=[96, 96]), r"input.size \[96, 96\] does not match the ground graph"),
    (lambda m: m["graphs"]["ground"].update(file="missing.onnx"), "missing.onnx: not found"),
    (lambda m: m["message"].update(bytes=1), r"message.bytes says 1; a 32×2×2 message at 32 bits is 512 bytes"),
    (lambda m: m["message"].update(bits=4), r"message.bits 4 needs the drone graph's outputs to be \['uint8'"),
])
def test_an_export_whose_model_json_does_not_match_its_graphs_is_a_clear_error(exports, tmp_path, edit, message):
    import shutil

    from caml_seg.core.errors import DataError
    from caml_seg.deploy.runtime import OnnxPredictor

    _, out = exports("caml")
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    meta = json.loads((bad / "model.json").read_text())
    edit(meta)
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=message):
        OnnxPredictor(bad)


def test_predict_shows_the_exported_pair_in_the_viewer_path(exports, tiny_dataset, tmp_path, capsys):
    run, out = exports("caml")
    strips = tmp_path / "strips"
    assert main(["predict", str(run), "--onnx", str(out), "--data", str(tiny_dataset), "--sequences", "seq_002",
                 "--max-frames", "3", "--strips", str(strips), "--quiet", "--no-amp"]) == 0
    printed = capsys.readouterr().out
    scores = dict(line.split(": mIoU ") for line in printed.splitlines() if ": mIoU " in line)
    assert set(scores) == {"caml", "onnx:caml"}
    assert scores["caml"].split()[0] == scores["onnx:caml"].split()[0]  # the same mIoU from both runtimes
    assert len(list(strips.glob("*.png"))) == 3
    # without a run: the dataset of the run it was exported from, into DIR/predict.rrd
    assert main(["predict", "--onnx", str(out), "--max-frames", "2", "--quiet"]) == 0
    assert (out / "predict.rrd").stat().st_size > 0


def test_predict_with_a_mismatched_export_is_exit_2(exports, tmp_path, capsys):
    import shutil

    _, out = exports("fcn")
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    meta = json.loads((bad / "model.json").read_text())
    meta["graphs"]["ground"]["inputs"][0]["shape"] = [1, 3, 96, 96]
    (bad / "model.json").write_text(json.dumps(meta))
    assert main(["predict", "--onnx", str(bad), "--max-frames", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{bad / 'model.json'}: does not match ground.onnx" in err and "Traceback" not in err


def test_bench_reports_the_message_bytes_model_json_states(tmp_path, capsys):
    out, kept = tmp_path / "bench.json", tmp_path / "exports"
    assert main(["bench", "--onnx", "--variants", "caml,fcn", "--size", "64", "--repeats", "1", "--json", str(out),
                 "--onnx-dir", str(kept)]) == 0
    printed = capsys.readouterr().out
    assert "| caml | drone.onnx |" in printed and "| fcn | ground.onnx |" in printed
    rows = {r["variant"]: r for r in json.loads(out.read_text())["rows"]}
    meta = json.loads((kept / "caml" / "model.json").read_text())["message"]
    # ResNet-18's stride-32 map at 64²: 512 × 2 × 2 float32, what the drone graph returned under onnxruntime
    assert rows["caml"]["message_bytes"] == meta["bytes"] == 512 * 2 * 2 * 4
    assert rows["caml"]["package_bytes"] == meta["package_bytes"]
    assert rows["fcn"]["message_bytes"] == 0 and json.loads((kept / "fcn" / "model.json").read_text())["message"] is None
    for r in rows.values():
        for g in r["graphs"]:
            assert g["torch_ms"] > 0 and g["onnx_ms"] > 0 and g["ratio"] == pytest.approx(g["onnx_ms"] / g["torch_ms"])
    assert [g["graph"] for g in rows["caml"]["graphs"]] == ["drone", "ground"]

"""caml-seg bench: the JSON contract and sizes that can be computed by hand."""

import json

from caml_seg.cli import main


def test_bench_json_contract_and_package_sizes(tmp_path, capsys):
    out = tmp_path / "bench.json"
    md = tmp_path / "bench.md"
    code = main(["bench", "--size", "64", "--variants", "fcn,caml", "--repeats", "1", "--train-batch", "1",
                 "--device", "cpu", "--json", str(out), "--markdown", str(md)])
    assert code == 0
    result = json.loads(out.read_text())
    assert result["size"] == [64, 64] and result["device"].startswith("cpu")
    rows = {r["variant"]: r for r in result["rows"]}
    for r in rows.values():
        for key in ("variant", "params", "latency_ms_frame", "latency_ms_batch32", "package_bytes",
                    "train_frames_per_s"):
            assert key in r
        assert r["latency_ms_frame"] > 0 and r["train_frames_per_s"] > 0
    # FCN is one robot: nothing is sent. CAML's drone sends its 512-channel stride-32 map:
    # at 64² that is 2×2, so 512·2·2·4 bytes + the 21-byte header (7 magic + 2 + 3·4 dims).
    assert rows["fcn"]["package_bytes"] == 0
    assert rows["caml"]["package_bytes"] == 512 * 2 * 2 * 4 + 21
    assert rows["caml"]["package_bytes_fp16"] == 512 * 2 * 2 * 2 + 21
    # the CAML student has one more ResNet-18 trunk (11,176,512 parameters) than FCN, plus fusion
    assert rows["caml"]["params"] - rows["fcn"]["params"] > 11_176_512
    assert rows["caml"]["gflops_frame"] > 1.8 * rows["fcn"]["gflops_frame"]
    table = md.read_text()
    assert "| caml |" in table and "| fcn |" in table
    assert "| caml |" in capsys.readouterr().out


def test_bench_rejects_unknown_variant(capsys):
    assert main(["bench", "--variants", "fcn,segformer"]) == 2
    assert "segformer" in capsys.readouterr().err

"""`caml-seg experiment` refuses to train at a size above the one it generates."""

from __future__ import annotations

from caml_seg.cli import main


def test_gen_size_below_the_training_size_is_a_usage_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CAML_SEG_DATA", str(tmp_path / "data"))
    args = ["experiment", "--worlds", "indoor", "--seeds", "0", "--out", str(tmp_path / "runs"),
            "--results", str(tmp_path / "r.md"), "--quiet"]
    assert main(args + ["--gen-size", "64"]) == 2  # the default preset trains at size=96
    err = capsys.readouterr().err
    assert "--gen-size 64 is below the training size=96" in err and "upsampled" in err
    assert main(args + ["--gen-size", "64", "size=128"]) == 2
    assert "training size=128" in capsys.readouterr().err
    assert main(args + ["--gen-size", "96", "--preset", "paper"]) == 2  # the paper preset trains at 224
    assert "training size=224 (preset 'paper')" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()  # refused before generating anything

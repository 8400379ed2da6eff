"""The CLI as a newcomer meets it: help for every command, usage errors exit 2 without a traceback."""

import subprocess
import sys

import pytest

from caml_seg.cli import COMMANDS, build_parser, main


def test_top_level_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "caml-seg" in out and "check-data" in out


@pytest.mark.parametrize("name", [c.replace("_", "-") for c in COMMANDS])
def test_every_command_is_installed_and_has_help(name, capsys):
    offered = build_parser()._subparsers._group_actions[0].choices
    assert name in offered
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: caml-seg {name}")
    assert len(out.splitlines()) > 4


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "usage: caml-seg" in capsys.readouterr().out


def test_console_entry_point_runs_as_module(tmp_path):
    r = subprocess.run([sys.executable, "-m", "caml_seg", "check-data", str(tmp_path / "absent")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "dataset folder does not exist" in r.stdout
    assert "Traceback" not in r.stderr

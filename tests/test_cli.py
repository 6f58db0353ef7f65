"""The parta2 command line: help lists every subcommand; errors exit non-zero."""

import subprocess
import sys

from parta2.cli import build_parser, main

SUBCOMMANDS = ["synth", "prepare", "train", "evaluate", "eval", "detect", "viz", "ablate", "demo"]


def test_help_lists_subcommands():
    text = build_parser().format_help()
    for name in SUBCOMMANDS:
        assert name in text


def test_module_entry_point_runs():
    out = subprocess.run(
        [sys.executable, "-m", "parta2", "--help"], capture_output=True, text=True, check=True
    )
    assert "synth" in out.stdout


def test_no_command_is_an_error(capsys):
    assert main([]) != 0


def test_eval_missing_folder_is_a_clean_error(tmp_path, capsys):
    rc = main(["eval", "--gt", str(tmp_path / "nope"), "--det", str(tmp_path / "nope2")])
    assert rc != 0
    err = capsys.readouterr().err
    assert "error" in err or "not built" in err

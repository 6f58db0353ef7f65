"""parta2.machine: the OpenMP waiting policy the ``parta2`` command runs with."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from parta2.cli import main
from parta2.machine import OPENMP_DEFAULTS, apply_openmp_policy

KEYS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")


def test_passive_waiting_unless_the_environment_chooses():
    env = {"PATH": "/bin"}
    assert apply_openmp_policy(env) == OPENMP_DEFAULTS and env["OMP_WAIT_POLICY"] == "PASSIVE"
    for key, value in (("OMP_WAIT_POLICY", "ACTIVE"), ("GOMP_SPINCOUNT", "20000"),
                       ("KMP_BLOCKTIME", "0")):
        env = {key: value}
        assert apply_openmp_policy(env) == {} and env == {key: value}


def test_the_command_sets_it_before_torch_is_imported(monkeypatch):
    for key in KEYS:
        monkeypatch.delenv(key, raising=False)
    with pytest.raises(SystemExit):
        main(["--version"])
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    # the OpenMP runtime reads it when torch loads, so the command's import must not load torch
    code = "import sys, parta2.cli; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0

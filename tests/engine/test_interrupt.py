"""A run interrupted in flight — Ctrl-C (graceful stop) or SIGKILL (hard kill) — and resumed
ends bit-identical to an uninterrupted one."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from engine_toy import params_of, toy_components, toy_config

from parta2.engine.checkpoint import load_checkpoint
from parta2.engine.runlog import read_metrics
from parta2.engine.train import train

TOY = Path(__file__).with_name("engine_toy.py")
OVER = ["train.checkpoint_every=1"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["ctrl-c", "kill"])
def test_interrupted_run_resumes_exactly(tmp_path, uninterrupted, sig):
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TOY.parent), *sys.path])}
    proc = subprocess.Popen([sys.executable, str(TOY), str(tmp_path), str(run), *OVER], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 60
    while len(read_metrics(run / "metrics.jsonl")) < 5:  # 18 steps of ~0.15 s
        assert proc.poll() is None, proc.stdout.read().decode()
        assert time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(sig)
    out = proc.communicate(timeout=60)[0].decode()
    step = load_checkpoint(run / "checkpoints" / "last.pt")["progress"]["step"]
    if sig == signal.SIGINT:  # graceful: finishes the step in flight, writes last.pt, exits 0
        assert proc.returncode == 0, out
        assert 5 <= step < 18 and f"stopped at step {step}" in (run / "log.txt").read_text()
    else:  # killed: the last checkpoint written survives (atomic), at most one step behind
        assert proc.returncode == -signal.SIGKILL
        assert 4 <= step < 18, out
    res = train(toy_config(OVER), tmp_path, run, components=toy_components(), resume=True,
                progress=False)
    assert res.finished and res.step == 18
    a, b = params_of(res.last_checkpoint), params_of(uninterrupted)
    assert all(torch.equal(a[k], b[k]) for k in a)

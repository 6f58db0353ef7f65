"""Issue 19, part G: no lost run, no diverging run saved as a result (through the CLI).

``parta2 train`` runs in-process (``parta2.cli.main``) with the toy components of
tests/engine/engine_toy.py substituted for parta2's model and data (a few ms per step);
only the model-config test builds the real model.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent / "engine"))

from engine_toy import ToyModel, toy_components  # noqa: E402

from parta2.cli import main  # noqa: E402
from parta2.engine.checkpoint import load_checkpoint  # noqa: E402
from parta2.engine.runlog import read_metrics  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TOY_YAML = """\
train:
  epochs: 1
  batch_size: 2
  num_workers: 0
  eval_split: ""
  log_every: 1
  plot: false
  lr: 0.01
  precise_bn_batches: 0
"""


class BNToy(ToyModel):
    """The toy with a BatchNorm layer; records its BN buffers (and the run's lock file) at the
    start of every training forward, i.e. the state the previous step left."""

    def __init__(self, run_dir: Path | None = None, **kw) -> None:
        super().__init__(dropout=0.0, **kw)
        self.mlp = nn.Sequential(nn.Linear(4, 32), nn.BatchNorm1d(32), nn.ReLU(), nn.Linear(32, 8))
        self.run_dir = run_dir
        self.history: list[list[torch.Tensor]] = []
        self.lock_text: list[str] = []

    def forward(self, batch):
        if self.training:
            bn = self.mlp[1]
            self.history.append([b.detach().clone() for b in bn.buffers()])
            if self.run_dir is not None:
                self.lock_text.append((self.run_dir / ".lock").read_text())
        return super().forward(batch)


def _use_toy(monkeypatch, **kw):
    """Make ``parta2 train`` build the toy components; returns the list of built models."""
    built: list[nn.Module] = []
    base = toy_components(dropout=0.0, drop=False)
    run_dir = kw.pop("run_dir", None)
    bn = kw.pop("bn", False)

    def build_model(cfg):
        model = BNToy(run_dir=run_dir, **kw) if bn else ToyModel(dropout=0.0, **kw)
        built.append(model)
        return model

    comps = type(base)(build_model, base.build_dataset, base.make_loader)
    monkeypatch.setattr("parta2.engine.train.default_components", lambda: comps)
    return built


def _train(tmp_path: Path, run: Path, *sets: str, resume: bool = False) -> int:
    cfg = tmp_path / "toy.yaml"
    if not cfg.exists():
        cfg.write_text(TOY_YAML)
    argv = ["train", "--config", str(cfg), "--data", str(tmp_path), "--out", str(run),
            "--device", "cpu"]
    for s in sets:
        argv += ["--set", s]
    return main(argv + (["--resume"] if resume else []))


# --------------------------------------------------------------------------- divergence


def test_diverging_run_stops_with_exit_1_and_saves_nothing(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch)
    run = tmp_path / "run"
    rc = _train(tmp_path, run, "train.lr=1000.0", "train.checkpoint_every=1", "train.epochs=3")
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "parta2 train: error: training diverged at step 2: loss " in err
    assert "vs running" in err and "lower train.lr (now 1000)" in err
    assert "Traceback" not in err
    # nothing saved at the divergent step: last.pt is step 3's, named with its step; no best.pt
    last = run / "checkpoints" / "last.pt"
    assert f"the last checkpoint is {last} (step 1)" in err
    assert load_checkpoint(last)["progress"]["step"] == 1
    assert not (run / "checkpoints" / "best.pt").exists()
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl")] == [1]
    assert "warning: training diverged at step 2" in (run / "log.txt").read_text()
    assert not (run / ".lock").exists()  # released on the exception too


def test_divergence_check_can_be_turned_off(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch)
    rc = _train(tmp_path, tmp_path / "run", "train.lr=1000.0", "train.divergence_factor=0")
    assert rc == 0, capsys.readouterr().err


def test_divergence_factor_is_validated(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch)
    rc = _train(tmp_path, tmp_path / "run", "train.divergence_factor=0.5")
    err = capsys.readouterr().err
    assert rc == 1 and "divergence_factor" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_healthy_run_is_not_flagged(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch)
    rc = _train(tmp_path, tmp_path / "run", "train.epochs=3")  # 18 steps, lr 0.01
    assert rc == 0, capsys.readouterr().err


# --------------------------------------------------------------------------- skipped steps


def test_skipped_step_leaves_batchnorm_statistics_bit_identical(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    built = _use_toy(monkeypatch, bn=True, nan_after=1, run_dir=run)
    rc = _train(tmp_path, run, "train.max_nonfinite_steps=2")
    err = capsys.readouterr().err
    assert rc == 1 and "2 consecutive steps with a non-finite loss" in err
    hist = built[0].history  # BN buffers at the start of forwards 1, 2, 3
    assert len(hist) == 3
    assert not torch.equal(hist[0][0], hist[1][0])  # step 1 (good) moved the running mean
    for before, after in zip(hist[1], hist[2]):  # step 2 skipped: every buffer as it was
        assert torch.equal(before, after)
    # the abort tells the truth about checkpoints: none was written
    assert "no checkpoint has been written (the first was due at step 6" in err
    assert "last.pt" not in err
    # the run held its lock while training, and released it
    assert built[0].lock_text[0].split()[0] == str(os.getpid())
    assert not (run / ".lock").exists()


def test_nonfinite_abort_names_the_checkpoint_that_exists(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch, nan_after=2)
    run = tmp_path / "run"
    rc = _train(tmp_path, run, "train.max_nonfinite_steps=3", "train.checkpoint_every=1")
    err = capsys.readouterr().err
    last = run / "checkpoints" / "last.pt"
    step = load_checkpoint(last)["progress"]["step"]
    assert rc == 1 and f"the last checkpoint is {last} (step {step})" in err


# --------------------------------------------------------------------------- one writer


_HOLDER = """\
import fcntl, os, socket, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, f"{os.getpid()} {socket.gethostname()} 0\\n".encode())
print("ready", flush=True)
time.sleep(60)
"""


@pytest.mark.skipif(os.name != "posix", reason="fcntl")
def test_second_writer_is_refused_naming_the_pid(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("sentinel\n")
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(run / ".lock")],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        rc = _train(tmp_path, run)
        err = capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    assert rc == 1, err
    assert f"is in use by process {holder.pid}" in err and str(run / ".lock") in err
    assert (run / "config.yaml").read_text() == "sentinel\n"  # nothing written
    assert not (run / "metrics.jsonl").exists() and not (run / "log.txt").exists()


def test_stale_lock_is_reported_and_replaced(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch)
    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").write_text(f"999999999 {socket.gethostname()} 0\n")  # no such process
    rc = _train(tmp_path, run)
    out = capsys.readouterr().out
    assert rc == 0
    assert "replaced a stale lock of process 999999999" in out
    assert "replaced a stale lock" in (run / "log.txt").read_text()
    assert not (run / ".lock").exists()


# --------------------------------------------------------------------------- validate first


@pytest.mark.parametrize("fault", ["model", "corrupt"])
def test_failed_resume_writes_nothing(tmp_path, monkeypatch, capsys, fault):
    _use_toy(monkeypatch)
    run = tmp_path / "run"
    assert _train(tmp_path, run) == 0
    before = {n: (run / n).read_bytes() for n in ("config.yaml", "log.txt", "metrics.jsonl")}
    last = run / "checkpoints" / "last.pt"
    if fault == "model":  # the config now builds a model the checkpoint does not fit

        class Wider(ToyModel):
            def __init__(self):
                super().__init__(dropout=0.0)
                self.mlp[0] = nn.Linear(4, 48)
                self.mlp[3] = nn.Linear(48, 8)

        comps = toy_components(dropout=0.0, drop=False)
        comps.build_model = lambda cfg: Wider()
        monkeypatch.setattr("parta2.engine.train.default_components", lambda: comps)
        expect = "does not match the model"
    else:
        last.write_bytes(last.read_bytes()[:5000])
        expect = "not a readable parta2 checkpoint"
    capsys.readouterr()
    rc = _train(tmp_path, run, "train.epochs=2", "train.lr=0.02", resume=True)
    err = capsys.readouterr().err
    assert rc == 1 and expect in err and "Traceback" not in err
    for name, data in before.items():
        assert (run / name).read_bytes() == data, name
    assert not (run / ".lock").exists()


def test_model_config_error_is_a_config_error_before_the_folder(tmp_path, capsys):
    run = tmp_path / "run"
    rc = main(["train", "--config", str(REPO / "configs" / "parta2_anchor_synth_small.yaml"),
               "--data", str(tmp_path / "no_data"), "--out", str(run), "--device", "cpu",
               "--set", "data.classes=[Truck]"])
    err = capsys.readouterr().err
    assert rc == 1 and "Truck" in err and "Traceback" not in err
    assert err.startswith("parta2 train: error: ")
    assert not run.exists()


# --------------------------------------------------------------------------- stale temporaries


def test_train_removes_stale_temporaries(tmp_path, monkeypatch, capsys):
    _use_toy(monkeypatch)
    run = tmp_path / "run"
    assert _train(tmp_path, run) == 0
    stale = [run / "checkpoints" / ".last.pt.k3j9x2ab.tmp", run / "checkpoints" / ".best.pt.q1.tmp",
             run / "metrics.jsonl.tmp"]
    for i, path in enumerate(stale):
        path.write_bytes(b"x" * 1024 * (i + 1))
    old = time.time() - 60
    for path in stale:
        os.utime(path, (old, old))
    other = run / "checkpoints" / "notes.tmp"  # not ours: kept
    other.write_text("mine")
    capsys.readouterr()
    assert _train(tmp_path, run, "train.epochs=2", resume=True) == 0
    out = capsys.readouterr().out
    assert "removed 3 stale temporary file(s) of an interrupted write (6.0 KB)" in out
    assert not any(p.exists() for p in stale) and other.exists()


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    argv = ["synth", "--out", str(root), "--frames", "2", "--val-fraction", "0", "--quiet"]
    assert main(argv) == 0
    return root


def test_prepare_removes_stale_temporaries_and_failed_prepare_leaves_none(synth, capsys):
    db = synth / "gt_database"
    db.mkdir(exist_ok=True)
    dead = db / "train_points.bin.999999999.tmp"  # a killed prepare's (pid not running)
    legacy = db / "val_index.json.tmp"  # the old pid-less name
    live = db / "train_points.bin.1.tmp"  # pid 1 is running: not touched
    dead.write_bytes(b"\0" * 2048)
    legacy.write_bytes(b"{}")
    live.write_bytes(b"\0")
    assert main(["prepare", "--data", str(synth), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "removed 2 stale temporary file(s) of an interrupted prepare (2.0 KB)" in out
    assert not dead.exists() and not legacy.exists() and live.exists()
    live.unlink()
    # a prepare that fails on a malformed label removes its own temporaries
    ids = (synth / "ImageSets" / "train.txt").read_text().split()
    label = synth / "training" / "label_2" / f"{ids[-1]}.txt"
    good = label.read_text()
    label.write_text("Car 0 0 not-a-number\n")
    try:
        rc = main(["prepare", "--data", str(synth), "--quiet"])
    finally:
        label.write_text(good)
    err = capsys.readouterr().err
    assert rc == 1 and label.name in err
    assert not list(db.glob("*.tmp"))

"""Checkpoints sized for inference (issue 19 "Size", issue 24 goal 5), through the CLI.

``best.pt`` is weights only (no optimiser/scheduler/scaler/RNG state) and serves
``detect`` / ``evaluate``; ``last.pt`` stays the full checkpoint and still resumes
bit-exactly; ``--resume`` refuses a weights-only file; inference reads and verifies
only the weights of either kind; version-1 files still read. The runs are the toy
model of tests/engine on real synthetic KITTI frames (2 train, 2 val).
"""

from __future__ import annotations

import shutil
import sys
import threading
from pathlib import Path

import pytest
import torch

_ENGINE_TESTS = str(Path(__file__).resolve().parent / "engine")
if _ENGINE_TESTS not in sys.path:  # engine_toy, test_resume's helpers
    sys.path.insert(0, _ENGINE_TESTS)

from engine_toy import ToyModel, params_of  # noqa: E402
from test_resume import _assert_same_checkpoints  # noqa: E402

import parta2.engine.build as engine_build  # noqa: E402
from parta2.cli import main  # noqa: E402
from parta2.engine.checkpoint import (  # noqa: E402
    CHECKPOINT_VERSION,
    TRAINING_KEYS,
    _legacy_digest,
    export_weights,
    load_checkpoint,
)
from parta2.engine.config import load_config  # noqa: E402
from parta2.engine.train import train  # noqa: E402

# 2 epochs x 2 steps (batch 1), evaluated after each epoch: best.pt is written
SETTINGS = ["data.sampler.enabled=false", "train.eval_split=val", "train.eval_every=1",
            "train.plot=false", "train.epochs=2", "train.batch_size=1", "train.num_workers=0",
            "train.lr=0.01", "train.log_every=1"]


def _toy_build(cfg):
    return ToyModel()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(data root, config file, uninterrupted run folder) — the run made by ``parta2 train``."""
    tmp = tmp_path_factory.mktemp("ckpt")
    assert main(["synth", "--out", str(tmp / "data"), "--frames", "4", "--quiet"]) == 0
    config = tmp / "toy.yaml"
    config.write_text("train:\n  seed: 0\n")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(engine_build, "_build_model", _toy_build)
        assert main(["train", "--config", str(config), "--data", str(tmp / "data"), "--out",
                     str(tmp / "run"), *[a for s in SETTINGS for a in ("--set", s)]]) == 0
    return tmp / "data", config, tmp / "run"


@pytest.fixture
def toy_builder(monkeypatch):
    monkeypatch.setattr(engine_build, "_build_model", _toy_build)


def _flip_inside(path: Path, tensor: torch.Tensor, out: Path) -> Path:
    """A copy of ``path`` with one bit flipped inside ``tensor``'s bytes (torch's reader
    does not notice; the digest must)."""
    raw = bytearray(path.read_bytes())
    at = raw.find(tensor.contiguous().numpy().tobytes())
    assert at > 0
    raw[at + 9] ^= 0x01
    out.write_bytes(bytes(raw))
    return out


def test_best_is_weights_only_and_smaller(world):
    _, _, run = world
    best, last = run / "checkpoints" / "best.pt", run / "checkpoints" / "last.pt"
    b = torch.load(best, map_location="cpu", weights_only=True)
    a = torch.load(last, map_location="cpu", weights_only=True)
    assert b["kind"] == "weights" and a["kind"] == "full"
    assert b["version"] == a["version"] == CHECKPOINT_VERSION
    assert not set(TRAINING_KEYS) & set(b)  # no optimiser / scheduler / scaler / RNG
    assert a["optimizer"]["state"] and a["rng"]
    assert b["model"].keys() == a["model"].keys() and b["class_names"] == ["Car", "Pedestrian",
                                                                              "Cyclist"]
    assert b["progress"]["step"] in (2, 4) and "Car/AP_R40/3d/moderate" in b["metrics"]
    assert best.stat().st_size < last.stat().st_size
    assert not list(best.parent.glob(".*.tmp"))  # written atomically, nothing left behind


def test_best_serves_detect_and_evaluate(world, toy_builder, tmp_path, capsys):
    data, _, run = world
    best = run / "checkpoints" / "best.pt"
    cloud = sorted((data / "training" / "velodyne").glob("*.bin"))[0]
    assert main(["detect", "--checkpoint", str(best), str(cloud), "--out", str(tmp_path / "d"),
                 "--device", "cpu"]) == 0
    assert "1 detections" in capsys.readouterr().out
    assert (tmp_path / "d" / f"{cloud.stem}.json").is_file()
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(data), "--split", "val",
                 "--out", str(tmp_path / "e"), "--device", "cpu"]) == 0
    assert (tmp_path / "e" / "metrics.json").is_file()
    # the model detect builds holds exactly the saved weights (built without random init)
    model, _ = engine_build.model_from_checkpoint(best, device="cpu")
    saved = params_of(best)
    assert all(torch.equal(v, saved[k]) for k, v in model.state_dict().items())


def test_last_still_resumes_bit_exactly(world, toy_builder, tmp_path):
    """Stopped mid-epoch 1, resumed with ``parta2 train --resume``: last.pt and best.pt
    equal the uninterrupted run's."""
    data, config, full = world
    cfg = load_config(config, SETTINGS)
    res = train(cfg, data, tmp_path / "run", max_steps=1, progress=False)
    assert not res.finished and res.step == 1
    assert main(["train", "--config", str(config), "--data", str(data), "--out",
                 str(tmp_path / "run"), "--resume", *[a for s in SETTINGS for a in ("--set", s)]
                 ]) == 0
    ckpts = tmp_path / "run" / "checkpoints"
    _assert_same_checkpoints(ckpts / "last.pt", full / "checkpoints" / "last.pt")
    a, b = params_of(ckpts / "best.pt"), params_of(full / "checkpoints" / "best.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_a_weights_only_file(world, toy_builder, tmp_path, capsys):
    data, config, full = world
    run = tmp_path / "run"
    shutil.copytree(full, run)
    shutil.copyfile(run / "checkpoints" / "best.pt", run / "checkpoints" / "last.pt")
    rc = main(["train", "--config", str(config), "--data", str(data), "--out", str(run),
               "--resume", *[a for s in SETTINGS for a in ("--set", s)]])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    assert "last.pt: a weights-only checkpoint" in err and "cannot be resumed" in err
    assert err.startswith("parta2 train: error:")


def test_inference_verifies_the_weights_only(world, toy_builder, tmp_path, capsys):
    """A flipped bit in a weight is refused by detect; one in the optimiser moments of a
    full checkpoint is not read by detect (memory-mapped, weights section only) but is
    refused by --resume."""
    data, config, full = world
    last = full / "checkpoints" / "last.pt"
    raw = torch.load(last, map_location="cpu", weights_only=True)
    cloud = str(sorted((data / "training" / "velodyne").glob("*.bin"))[0])
    bad_weight = _flip_inside(last, raw["model"]["mlp.0.weight"], tmp_path / "w.pt")
    rc = main(["detect", "--checkpoint", str(bad_weight), cloud, "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err
    assert rc == 1 and "w.pt: checkpoint is corrupt (content digest mismatch)" in err
    moment = raw["optimizer"]["state"][0]["exp_avg_sq"]
    run = tmp_path / "run"
    shutil.copytree(full, run)
    _flip_inside(last, moment, run / "checkpoints" / "last.pt")
    assert main(["detect", "--checkpoint", str(run / "checkpoints" / "last.pt"), cloud, "--out",
                 str(tmp_path / "d2"), "--device", "cpu"]) == 0
    capsys.readouterr()
    rc = main(["train", "--config", str(config), "--data", str(data), "--out", str(run),
               "--resume", *[a for s in SETTINGS for a in ("--set", s)]])
    err = capsys.readouterr().err
    assert rc == 1 and "checkpoint is corrupt" in err and "Traceback" not in err


def test_version_1_checkpoints_still_read(world, toy_builder, tmp_path, capsys):
    """A file of the format before the two kinds (one BLAKE2b digest over everything):
    detect reads it, a flipped bit is still caught, export_weights makes it small."""
    data, _, full = world
    raw = torch.load(full / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    old = {k: v for k, v in raw.items() if k not in ("kind", "digest")}
    old["version"] = 1
    old["digest"] = _legacy_digest(old)
    v1 = tmp_path / "v1.pt"
    torch.save(old, v1)
    assert load_checkpoint(v1)["optimizer"] is not None
    cloud = str(sorted((data / "training" / "velodyne").glob("*.bin"))[0])
    assert main(["detect", "--checkpoint", str(v1), cloud, "--out", str(tmp_path / "d"),
                 "--device", "cpu"]) == 0
    bad = _flip_inside(v1, old["model"]["box.weight"], tmp_path / "bad.pt")
    capsys.readouterr()
    assert main(["detect", "--checkpoint", str(bad), cloud, "--out", str(tmp_path / "d")]) == 1
    assert "bad.pt: checkpoint is corrupt" in capsys.readouterr().err
    export_weights(v1, tmp_path / "w.pt")
    w = load_checkpoint(tmp_path / "w.pt")
    assert w["kind"] == "weights" and w["version"] == CHECKPOINT_VERSION
    assert not set(TRAINING_KEYS) & set(w)
    assert (tmp_path / "w.pt").stat().st_size < v1.stat().st_size
    assert all(torch.equal(w["model"][k], old["model"][k]) for k in old["model"])


def test_skipping_random_init_is_thread_local():
    """The no-init mode model_from_checkpoint builds under draws nothing (the RNG does not
    move) and leaves a model built meanwhile in another thread initialised as usual."""
    inside, release, drew = threading.Event(), threading.Event(), []

    def hold():
        with engine_build.SkipRandomInit():
            state = torch.get_rng_state()
            torch.nn.Linear(64, 64)
            drew.append(not torch.equal(state, torch.get_rng_state()))
            inside.set()
            release.wait(10)

    t = threading.Thread(target=hold)
    t.start()
    assert inside.wait(10)
    try:
        torch.manual_seed(7)
        a = torch.nn.Linear(16, 16).weight.detach().clone()
    finally:
        release.set()
        t.join()
    assert drew == [False]
    torch.manual_seed(7)
    assert torch.equal(a, torch.nn.Linear(16, 16).weight)

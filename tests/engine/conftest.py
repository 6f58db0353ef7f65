"""Fixtures of tests/engine: the toy components (engine_toy.py) importable by name."""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # spawned test processes unpickle engine_toy by module name
    sys.path.insert(0, _HERE)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A 4-frame synthetic KITTI-layout dataset (2 train, 2 val frames)."""
    from parta2.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, frames=4, seed=3, val_fraction=0.5, progress=False)
    return root


@pytest.fixture(scope="session")
def uninterrupted(tmp_path_factory) -> Path:
    """last.pt of an uninterrupted default toy run (3 epochs x 6 steps)."""
    from engine_toy import toy_components, toy_config

    from parta2.engine.train import train

    run = tmp_path_factory.mktemp("full")
    res = train(toy_config(), run, run / "run", components=toy_components(), progress=False)
    assert res.finished and res.step == 18  # 3 epochs x ceil(12 / 2)
    return res.last_checkpoint

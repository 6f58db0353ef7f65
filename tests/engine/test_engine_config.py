"""Run configs: unknown keys and bad values are ConfigErrors naming the dotted key."""

from __future__ import annotations

from pathlib import Path

import pytest

from parta2.cli import main
from parta2.engine.config import Config, load_config, save_config
from parta2.errors import ConfigError

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml"))


@pytest.mark.parametrize("text, key", [
    ("train:\n  lrr: 0.1\n", "train.lrr"),
    ("model:\n  backbone:\n    foo: 1\n", "model.backbone.foo"),
    ("trian:\n  lr: 0.1\n", "trian"),
    ("data:\n  augment:\n    flipp: true\n", "data.augment.flipp"),
])
def test_unknown_key_in_file(tmp_path, text, key):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=f"unknown config key {key}"):
        load_config(path)


def test_bad_overrides():
    with pytest.raises(ConfigError, match="train.epochs"):
        load_config(None, ["train.epochs=abc"])
    with pytest.raises(ConfigError, match="unknown config key train.nope"):
        load_config(None, ["train.nope=1"])
    with pytest.raises(ConfigError, match="schedule"):
        load_config(None, ["train.schedule=linear"])
    with pytest.raises(ConfigError, match="lr must be > 0"):
        load_config(None, ["train.lr=0"])


def test_overrides_and_round_trip(tmp_path):
    cfg = load_config(None, ["train.lr=0.003", "train.schedule=onecycle", "data.classes=[Car]"])
    assert cfg.train.lr == 0.003 and cfg.class_names == ["Car"]
    save_config(cfg, tmp_path / "c.yaml")
    assert load_config(tmp_path / "c.yaml") == cfg
    assert load_config(None) == Config()


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_shipped_configs_load(path):
    cfg = load_config(path)
    assert cfg.class_names


def test_cli_train_with_unknown_key_exits_with_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  learning_rate: 0.1\n")
    rc = main(["train", "--config", str(bad), "--data", str(tmp_path), "--out",
               str(tmp_path / "run")])
    assert rc == 1
    assert "train.learning_rate" in capsys.readouterr().err
    rc = main(["train", "--config", str(tmp_path / "missing.yaml"), "--data", str(tmp_path),
               "--out", str(tmp_path / "run")])
    assert rc == 1


def test_unknown_best_metric_fails_before_training(tmp_path):
    from engine_toy import toy_components, toy_config

    from parta2.engine.train import train

    with pytest.raises(ConfigError, match="best_metric"):
        train(toy_config(["train.best_metric=Car/AP/3d"]), tmp_path, tmp_path / "run",
              components=toy_components(), progress=False)

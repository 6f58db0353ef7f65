"""parta2.config: typed dataclass <-> YAML with validated overrides."""

from dataclasses import dataclass, field
from typing import Literal

import pytest

from parta2.config import apply_overrides, from_dict, load_yaml, parse_override, save_yaml, to_dict
from parta2.errors import ConfigError


@dataclass
class Inner:
    size: tuple[float, float, float] = (0.05, 0.05, 0.1)
    count: int = 5
    mode: Literal["max", "avg"] = "max"


@dataclass
class Outer:
    name: str = "x"
    lr: float = 1e-3
    flag: bool = False
    classes: list[str] = field(default_factory=lambda: ["Car"])
    inner: Inner = field(default_factory=Inner)
    limit: int | None = None


def test_defaults_and_nested_values():
    cfg = from_dict(Outer, {"lr": 2, "inner": {"count": 7, "size": [1, 2, 3]}})
    assert cfg.lr == 2.0 and isinstance(cfg.lr, float)
    assert cfg.inner.count == 7
    assert cfg.inner.size == (1.0, 2.0, 3.0)
    assert cfg.classes == ["Car"]


def test_unknown_key_is_an_error_naming_the_dotted_key():
    with pytest.raises(ConfigError, match=r"inner\.cuont"):
        from_dict(Outer, {"inner": {"cuont": 3}})
    with pytest.raises(ConfigError, match="unknown config key nmae"):
        from_dict(Outer, {"nmae": "y"})


@pytest.mark.parametrize(
    "data, key",
    [
        ({"lr": "fast"}, "lr"),
        ({"flag": 1}, "flag"),
        ({"inner": {"count": 2.5}}, "inner.count"),
        ({"inner": {"size": [1, 2]}}, "inner.size"),
        ({"inner": {"mode": "sum"}}, "inner.mode"),
        ({"classes": "Car"}, "classes"),
    ],
)
def test_wrong_types_are_errors(data, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        from_dict(Outer, data)


def test_optional():
    assert from_dict(Outer, {"limit": None}).limit is None
    assert from_dict(Outer, {"limit": 3}).limit == 3


def test_overrides_parse_yaml_values():
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    assert parse_override("flag=true") == (["flag"], True)
    data = apply_overrides({"inner": {"count": 1}}, ["inner.count=9", "lr=0.5"])
    cfg = from_dict(Outer, data)
    assert cfg.inner.count == 9 and cfg.lr == 0.5
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("novalue")
    with pytest.raises(ConfigError, match=r"inner\.nope"):
        from_dict(Outer, apply_overrides({}, ["inner.nope=1"]))


def test_yaml_round_trip(tmp_path):
    cfg = from_dict(Outer, {"name": "run", "inner": {"mode": "avg"}})
    path = tmp_path / "c.yaml"
    save_yaml(cfg, path)
    assert from_dict(Outer, load_yaml(path)) == cfg
    assert to_dict(cfg)["inner"]["size"] == [0.05, 0.05, 0.1]


def test_load_yaml_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_yaml(bad)

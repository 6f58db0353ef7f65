"""docs/decisions.md's hyper-parameter table is what docs/hyperparameters.py makes of the configs.

Regenerate with ``python docs/hyperparameters.py --write`` after changing a config.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("hyperparameters", ROOT / "docs" / "hyperparameters.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


HP = _module()


def test_the_table_in_decisions_md_is_up_to_date():
    assert HP.section(HP.DOC.read_text()) == HP.render(), (
        "docs/decisions.md is stale: run `python docs/hyperparameters.py --write`")


def test_every_departure_and_every_silent_value_says_why():
    assert HP.check(HP.ROWS, HP.load_configs()) == []


def test_a_silent_departure_is_caught():
    cfgs = HP.load_configs()
    row = next(r for r in HP.ROWS if r.name.startswith("final NMS"))
    anchor = cfgs["anchor"]
    rh = dataclasses.replace(anchor.model.roi_head, nms_threshold=0.1)
    cfgs["anchor"] = dataclasses.replace(anchor, model=dataclasses.replace(anchor.model, roi_head=rh))
    assert any("final NMS" in line and "0.1" in line for line in HP.check([row], cfgs))
    with_why = dataclasses.replace(row, why="a reason")
    assert HP.check([with_why], cfgs) == []


@pytest.mark.parametrize("name", ["part aggregation", "optimizer", "voxel input feature"])
def test_rows_read_the_configs(name):
    cfgs = HP.load_configs()
    row = next(r for r in HP.ROWS if r.name == name)
    assert row.value(cfgs["anchor"]) == {"part aggregation": "paper", "optimizer": "adamw",
                                         "voxel input feature": 3}[name]

"""Overriding one nested key keeps every other key of its section (issue: partial mappings).

A partial mapping for a nested section is merged onto that section's own default, not
onto the defaults of the field's class: ``--set model.proposal.test.pre_max=1024`` must
keep the test-time ``post_max`` 100 and the variant's NMS threshold.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from parta2.config import from_dict, to_dict
from parta2.engine.config import config_to_dict, load_config
from parta2.model.config import ModelConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SOURCES = [None, CONFIGS / "parta2_anchor_kitti.yaml", CONFIGS / "parta2_free_kitti.yaml"]


def _leaves(obj, prefix: str = ""):
    """(dotted key, plain value) of every non-section field of a config tree (a mapping-valued
    field such as ``data.sampler.sample_groups`` is one value: a mapping given replaces it)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", to_dict(value)


def _get(data: dict, path: str):
    for part in path.split("."):
        data = data[part]
    return data


@pytest.mark.parametrize("source", SOURCES, ids=lambda s: "defaults" if s is None else s.stem)
def test_every_single_key_override_keeps_all_other_keys(source):
    reference = config_to_dict(load_config(source))
    leaves = [(p, v) for p, v in _leaves(load_config(source)) if p.count(".") >= 2]  # nested
    assert len(leaves) > 50
    for path, value in leaves:
        got = config_to_dict(load_config(source, [f"{path}={json.dumps(value)}"]))
        assert got == reference, f"--set {path}=<its own value> changed other keys"


@pytest.mark.parametrize("source", SOURCES[1:], ids=lambda s: s.stem)
def test_a_changed_nested_key_changes_only_itself(source):
    reference = config_to_dict(load_config(source))
    got = config_to_dict(load_config(source, ["model.proposal.test.pre_max=1024"]))
    assert _get(got, "model.proposal.test.pre_max") == 1024
    got["model"]["proposal"]["test"]["pre_max"] = reference["model"]["proposal"]["test"]["pre_max"]
    assert got == reference


def test_partial_proposal_test_keeps_the_section_defaults():
    anchor = load_config(None, ["model.proposal.test.pre_max=1024"]).model.proposal.test
    assert (anchor.pre_max, anchor.post_max, anchor.iou_threshold) == (1024, 100, 0.7)
    free = load_config(None, ["model.variant=free", "model.point_head.multiclass_seg=true",
                              "model.proposal.test.pre_max=1024"]).model.proposal.test
    assert (free.pre_max, free.post_max, free.iou_threshold) == (1024, 100, 0.85)
    train = load_config(None, ["model.proposal.train.post_max=300"]).model.proposal.train
    assert (train.pre_max, train.post_max, train.iou_threshold) == (9000, 300, 0.8)


def test_a_free_yaml_whose_proposal_test_omits_the_threshold_gets_the_variants():
    cfg = from_dict(ModelConfig, {"variant": "free", "point_head": {"multiclass_seg": True},
                                  "proposal": {"test": {"pre_max": 4096, "post_max": 100}}})
    assert cfg.proposal.test.iou_threshold == 0.85


def test_unknown_nested_keys_are_still_named():
    from parta2.errors import ConfigError

    with pytest.raises(ConfigError, match=r"model\.proposal\.test\.pre_maxx"):
        load_config(None, ["model.proposal.test.pre_maxx=1"])

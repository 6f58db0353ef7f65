"""ModelConfig: the shipped configs load, variant defaults resolve, bad keys are errors."""

from __future__ import annotations

import pytest
from model_testkit import CONFIGS

from parta2.config import from_dict, load_yaml, to_dict
from parta2.errors import ConfigError
from parta2.model.config import ModelConfig

CONFIG_FILES = ["parta2_anchor_kitti", "parta2_free_kitti", "parta2_anchor_synth_small",
                "parta2_free_synth_small"]


@pytest.mark.parametrize("name", CONFIG_FILES)
def test_shipped_configs_load(name):
    raw = load_yaml(CONFIGS / f"{name}.yaml")
    assert set(raw) <= {"description", "data", "model", "train"}
    cfg = from_dict(ModelConfig, raw["model"])
    assert cfg.variant == ("anchor" if "anchor" in name else "free")
    assert from_dict(ModelConfig, to_dict(cfg)) == cfg  # saved config round-trips


def test_paper_defaults_per_variant():
    a = ModelConfig()
    assert a.backbone.decoder_channels == (64, 64, 32, 16) and a.backbone.decoder_fusion == "residual"
    assert a.proposal.test.iou_threshold == 0.7 and a.proposal.test.post_max == 100
    assert a.proposal.train.iou_threshold == 0.8 and a.proposal.train.post_max == 512
    assert a.point_head.multiclass_seg is False and a.point_feature_channels == 16
    f = from_dict(ModelConfig, {"variant": "free"})
    assert f.backbone.decoder_channels == (128,) * 4 and f.backbone.decoder_fusion == "concat"
    assert f.proposal.test.iou_threshold == 0.85 and f.point_head.multiclass_seg is True
    assert f.point_feature_channels == 128
    r = a.roi_head
    assert (r.pool_size, r.roi_per_image, r.fg_fraction, r.fg_iou) == ((14, 14, 14), 128, 0.5, 0.55)
    assert (r.score_iou_lo, r.score_iou_hi, r.nms_threshold) == (0.25, 0.75, 0.01)
    assert a.loss.rpn_box == 2.0 and a.loss.point_box == 2.0


@pytest.mark.parametrize("bad, match", [
    ({"variant": "both"}, "variant"),
    ({"backbone": {"decoder_width": 3}}, "backbone.decoder_width"),
    ({"roi_head": {"score_type": "soft"}}, "roi_head.score_type"),
    ({"variant": "free", "point_head": {"multiclass_seg": False}}, "multiclass_seg"),
])
def test_bad_config_is_an_error(bad, match):
    with pytest.raises(ConfigError, match=match):
        from_dict(ModelConfig, bad)

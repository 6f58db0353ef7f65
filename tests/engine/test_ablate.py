"""``parta2 ablate``: the settings table, the generated comparisons/Markdown, one tiny real run."""

from __future__ import annotations

import json
import warnings

import pytest

from parta2.engine.ablate import (
    DEFAULT_SETTINGS,
    SETTINGS,
    compare,
    render_markdown,
    run_ablation,
    select_settings,
    setting_config,
)
from parta2.errors import ConfigError

#: a much smaller grid and stage-II sample so a real step takes seconds on the CPU
TINY = [
    "data.point_cloud_range=[0,-10.24,-3,20.48,10.24,1]", "data.max_voxels_train=2000",
    "data.max_voxels_test=3000", "train.batch_size=1", "train.plot=false",
    "model.roi_head.roi_per_image=16", "model.proposal.test.post_max=20",
    "model.roi_head.pool_size=[6,6,6]", "model.roi_head.shared_fc=[64,64]",  # small checkpoints
]


def test_setting_names_are_unique_and_references_exist():
    names = [s.name for s in SETTINGS]
    assert len(names) == len(set(names))
    for s in SETTINGS:
        assert s.reference is None or s.reference in names, s.name
        assert (s.paper_reference is None) == (s.reference is None or s.paper is None), s.name
        if s.paper is not None and s.paper_reference is not None:
            assert s.paper.table == s.paper_reference.table, s.name  # same table compared
    assert {"full", "fixed_pool", "fc", "no_part", "stage1", "cls_score", "free"} <= set(
        DEFAULT_SETTINGS)


@pytest.mark.parametrize("setting", SETTINGS, ids=lambda s: s.name)
def test_every_setting_loads_and_builds(setting):
    from parta2.model import build_model
    from parta2.model.roi_head import FCAggregation

    # shared FC shrunk (the 256*7^3 -> 512 layer is 45M weights to initialise): the switches
    # under test pick modules, not widths
    cfg = setting_config(setting, overrides=["data.classes=[Car]", "model.roi_head.shared_fc=[64]"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. "roi_head not built": the setting would be wrong
        model = build_model(cfg.model, cfg.class_names)
    m, rh = cfg.model, cfg.model.roi_head
    assert m.variant == setting.variant
    assert (model.roi_head is None) == m.stage_one_only == setting.name.startswith("stage1")
    assert m.use_part_supervision == ("no_part" not in setting.name)
    assert rh.fixed_size_pooling == (setting.name == "fixed_pool")
    assert rh.score_type == ("cls" if setting.name == "cls_score" else "iou")
    if model.roi_head is not None:
        assert isinstance(model.roi_head.aggregation, FCAggregation) == (rh.aggregation == "fc")
    assert (cfg.train.seed == 1) == (setting.name == "full_seed1")


def test_budget_sets_epochs_and_turns_off_eval():
    full = select_settings("full")[0]
    cfg = setting_config(full, overrides=["train.batch_size=2"], budget=9, train_frames=4)
    assert cfg.train.epochs == 5 and cfg.train.eval_split == "" and cfg.train.eval_every == 0
    # the setting's switches win over the user's overrides
    fc = select_settings(["fc"])[0]
    assert setting_config(fc, overrides=["model.roi_head.aggregation=sparse_conv"]
                          ).model.roi_head.aggregation == "fc"


def test_select_settings():
    assert [s.name for s in select_settings(None)] == list(DEFAULT_SETTINGS)
    assert [s.name for s in select_settings("fc, full,fc")] == ["fc", "full"]
    with pytest.raises(ConfigError, match="nope"):
        select_settings("full,nope")


def _rec(name, r40, r11=None, recall=None, **other):
    flat = {"Car/AP_R40/3d/moderate": r40, "Car/AP_R11/3d/moderate": r11 if r11 is not None
            else r40, "Car/AP_R40/bev/moderate": r40 + 5,
            "Car@relaxed/AP_R40/3d/moderate": r40 + 10}
    if recall is not None:
        flat["recall/Car/0.7/100"] = recall
    for cls, v in other.items():
        flat[f"{cls}/AP_R40/3d/moderate"] = v
    return {"name": name, "overrides": [], "variant": "free" if name == "free" else "anchor",
            "steps": 2, "train_seconds": 1.0, "seconds_per_step": 0.5, "seconds_per_frame": 0.1,
            "num_parameters": 10, "flat": flat}


def test_comparisons_and_markdown_follow_the_measured_numbers():
    records = {
        "full": _rec("full", 50.0, recall=80.0),
        "full_seed1": _rec("full_seed1", 50.5, recall=80.0),  # spread 0.5
        "fixed_pool": _rec("fixed_pool", 45.0),  # paper -0.86: same, 5.8x
        "fc": _rec("fc", 53.0),  # paper -0.15: opposite
        "cls_score": _rec("cls_score", 50.2),  # |0.2| <= 0.5: within noise
        "stage1": _rec("stage1", 0.0, recall=70.0),
        "stage1_no_part": _rec("stage1_no_part", 0.0, recall=60.0),  # both 0 AP
        "free": _rec("free", 40.0, recall=75.0, Cyclist=10.0),
    }
    comps, noise = compare(records)
    assert noise["car_3d"] == pytest.approx(0.5) and noise["recall"] == 0.0
    by = {(c["setting"], c["quantity"]): c for c in comps}
    assert by["fixed_pool", "car_3d"]["verdict"] == "same direction"
    assert by["fixed_pool", "car_3d"]["ours_delta"] == pytest.approx(-5.0)
    assert by["fixed_pool", "car_3d"]["paper_delta"] == pytest.approx(78.61 - 79.47)
    assert "5.8x the paper's size" in by["fixed_pool", "car_3d"]["sentence"]
    assert by["fc", "car_3d"]["verdict"] == "opposite direction"
    assert by["cls_score", "car_3d"]["verdict"] == "within noise"
    assert by["stage1_no_part", "car_3d"]["verdict"] == "no signal (both 0)"
    assert by["stage1_no_part", "car_3d_iou05"]["verdict"] == "within noise"  # 10 vs 10
    assert by["fixed_pool", "car_3d_iou05"]["ours_delta"] == pytest.approx(-5.0)
    assert by["stage1_no_part", "recall"]["verdict"] == "same direction"  # 70 -> 60, paper -0.09
    assert by["stage1", "recall"]["ours_delta"] == pytest.approx(-10.0)
    assert by["free", "cyclist_3d"]["ours_reference"] is None  # full has no Cyclist number
    assert by["free", "cyclist_3d"]["verdict"] == "not measured"
    assert ("full", "car_3d") not in by and ("full_seed1", "car_3d") not in by

    meta = {"data": "D", "train_frames": 4, "val_frames": 2, "budget": 2, "batch_size": 1,
            "seed": 0, "base_config": "B", "overrides": [], "machine": "M", "date": "today",
            "finished": True}
    md = render_markdown({"meta": meta, "settings": records, "comparisons": comps,
                          "noise": noise})
    rows = [line for line in md.splitlines() if line.startswith("| `")]
    table = rows[:len(records)]
    assert [r.split("`")[1] for r in table] == list(records)
    assert "| `fixed_pool` | Table 2 (tab:roiaware)" in md and "78.61" in md
    assert "-5.00" in md and "same direction" in md and "opposite direction" in md
    assert md.count("\n- ") == len(comps)
    assert "Summary (generated): Car 3D AP moderate (IoU 0.7): 3 same direction, 1 opposite" in md


def test_seed_replicates_are_paired_with_the_reference_at_the_same_seed():
    records = {
        "full": _rec("full", 50.0), "full_seed1": _rec("full_seed1", 51.0),  # spread 1.0
        "fixed_pool": _rec("fixed_pool", 45.0),
        "fixed_pool_seed1": _rec("fixed_pool_seed1", 48.0),  # -5, -3: mean -4, same direction
        "fc": _rec("fc", 48.0), "fc_seed1": _rec("fc_seed1", 53.5),  # -2, +2.5: signs disagree
        "cls_score_seed1": _rec("cls_score_seed1", 49.0),  # no seed-0 run: the seed-1 pair alone
    }
    comps, noise = compare(records)
    by = {(c["setting"], c["quantity"]): c for c in comps}
    fp = by["fixed_pool", "car_3d"]
    assert fp["ours_deltas"] == pytest.approx([-5.0, -3.0])
    assert fp["ours_delta"] == pytest.approx(-4.0) and fp["verdict"] == "same direction"
    assert fp["ours_reference"] == pytest.approx(50.5) and fp["ours_setting"] == pytest.approx(46.5)
    assert "mean of 2 seeds, per seed -5.00, -3.00" in fp["sentence"]
    fc = by["fc", "car_3d"]
    assert fc["ours_delta"] == pytest.approx(0.25) and fc["verdict"] == "within noise"
    assert by["cls_score", "car_3d"]["ours_deltas"] == pytest.approx([-2.0])
    assert noise["car_3d"] == pytest.approx(1.0)
    # a third seed of the reference widens the spread to its range
    _, noise3 = compare(dict(records, full_seed2=_rec("full_seed2", 47.5)))
    assert noise3["car_3d"] == pytest.approx(3.5)

    meta = {"data": "D", "train_frames": 4, "val_frames": 2, "budget": 2, "batch_size": 1,
            "seed": 0, "seeds": [0, 1], "base_config": "B", "overrides": [], "machine": "M",
            "date": "today", "finished": True}
    md = render_markdown({"meta": meta, "settings": records, "comparisons": comps,
                          "noise": noise})
    rows = {}
    for r in md.splitlines():  # the first table's row of each key (the cost table repeats them)
        if r.startswith("| `"):
            rows.setdefault(r.split("`")[1], r)
    assert "-4.00 (-4.00), mean of 2 seeds" in rows["fixed_pool"]
    assert "-3.00 vs `full_seed1`" in rows["fixed_pool_seed1"]
    assert "seed replicate (mean in `fixed_pool`)" in rows["fixed_pool_seed1"]
    assert "seed spread" in rows["full_seed1"] and "`--seeds 0,1`" in md


def test_seed_jobs_and_finished_replicates_are_found(tmp_path):
    from parta2.cli.ablate import _parse_seeds
    from parta2.engine.ablate import _jobs, _plain, _with_others
    from parta2.engine.config import config_to_dict

    chosen = select_settings("full,full_seed1,fc")
    jobs = _jobs(chosen, [0, 1], 0)
    assert [(key, s.name, k) for key, s, k in jobs] == [
        ("full", "full", None), ("full_seed1", "full", 1), ("fc", "fc", None),
        ("fc_seed1", "fc", 1)]
    assert [key for key, _, _ in _jobs(chosen, None, 0)] == ["full", "full_seed1", "fc"]
    assert _parse_seeds("0, 1") == [0, 1] and _parse_seeds(None) is None
    with pytest.raises(ConfigError, match="--seeds"):
        _parse_seeds("0,x")

    # a replicate run left in OUT/runs by another call is gathered only with the same config
    fc = select_settings("fc")[0]
    good = _plain(config_to_dict(setting_config(fc, overrides=["train.seed=1"], budget=2,
                                                train_frames=4)))
    for key, cfg in (("fc_seed1", good), ("fc_seed2", good), ("bogus_seed1", good)):
        (tmp_path / "runs" / key).mkdir(parents=True)
        (tmp_path / "runs" / key / "ablation_record.json").write_text(json.dumps(
            dict(_rec(key, 40.0), budget=2, config=cfg)))
    merged = _with_others({"fc": _rec("fc", 45.0), "full": _rec("full", 50.0)}, tmp_path,
                          2, None, [], 4)
    assert list(merged) == ["full", "fc", "fc_seed1"]  # fc_seed2's config has seed 1


@pytest.mark.slow
def test_tiny_real_ablation_writes_table_and_reuses_runs(synth_root, tmp_path):
    from parta2.data.database import build_database

    build_database(synth_root, split="train", progress=False)
    out = tmp_path / "abl"
    res = run_ablation(synth_root, out, budget=1, settings="full", overrides=TINY,
                       progress=False, device="cpu")
    assert list(res["settings"]) == ["full"] and res["settings"]["full"]["steps"] == 1
    assert res["meta"]["finished"]
    md = (out / "ablation.md").read_text()
    data = json.loads((out / "ablation.json").read_text())
    assert [r for r in md.splitlines() if r.startswith("| `full`")]
    assert "Car/AP_R40/3d/moderate" in data["settings"]["full"]["flat"]
    assert (out / "runs" / "full" / "eval" / "metrics.json").is_file()
    # same command again: the evaluated setting is reused, not retrained
    again = run_ablation(synth_root, out, budget=1, settings="full", overrides=TINY,
                         progress=False, device="cpu")
    assert again["settings"]["full"]["train_seconds"] == res["settings"]["full"]["train_seconds"]
    # --seeds 0,1: the seed-0 run is reused, the replicate trained as runs/full_seed1
    seeded = run_ablation(synth_root, out, budget=1, settings="full", overrides=TINY, seeds=[0, 1],
                          progress=False, device="cpu")
    assert list(seeded["settings"]) == ["full", "full_seed1"]
    assert seeded["settings"]["full"]["train_seconds"] == res["settings"]["full"]["train_seconds"]
    rec = json.loads((out / "runs" / "full_seed1" / "ablation_record.json").read_text())
    assert rec["name"] == "full_seed1" and rec["config"]["train"]["seed"] == 1
    assert seeded["meta"]["seeds"] == [0, 1] and "`--seeds 0,1`" in (out / "ablation.md").read_text()

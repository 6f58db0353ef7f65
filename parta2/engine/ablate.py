"""``parta2 ablate``: the paper's ablations trained with equal budgets, beside the paper's numbers.

``parta2 ablate --data DIR --out OUT [--budget ITERS] [--config CFG] [--settings a,b]
[--set key=value ...]`` trains every setting of :data:`SETTINGS` (or the named
subset) on the ``train`` split of one dataset with the same number of optimiser
steps, the same ``train.seed`` (same initial draws, data order and augmentation)
and the same data, evaluates each final model on ``val`` with the KITTI metric
(``engine.evaluate.evaluate_model``) and writes

* ``OUT/runs/<setting>/`` — the run folder (``config.yaml``, ``checkpoints/last.pt``,
  ``log.txt``, ``metrics.jsonl``) and ``eval/`` (KITTI result files, ``metrics.json``);
* ``OUT/ablation.json`` — every setting's overrides, steps, timings and flat metrics,
  plus the comparisons below;
* ``OUT/ablation.md`` — the table: our Car 3D AP (R40 and R11, moderate), BEV AP and
  proposal recall beside the paper's figures, and one generated sentence per
  comparison saying whether our number moves the way the paper's does and by how much.

Both files are rewritten after every setting, so a long ablation can be watched.
Re-running into the same ``OUT`` reuses the settings already evaluated with the
same config and resumes an interrupted one.

Settings (paper §4.1; tables numbered in the order of the LaTeX source, the
TPAMI numbering): Table 2 RoI-aware vs fixed-size pooling and sparse conv vs FC
stage II; Table 3 pooling sizes; Table 4 part-aggregation structures; Table 6
(and the recall of Tables 1/5) anchor vs anchor-free proposals; Table 7 part
supervision and stage I only vs both stages; Table 8 IoU-guided vs classification
scoring. Every comparison is a pair (setting, reference) of the same table, and
the verdict compares our difference with the paper's. ``full_seed1`` is the
reference trained with ``train.seed=1``: its difference to ``full`` is the
seed-to-seed spread (one pair — a crude yardstick) under which a difference is
called "within noise".

Budget. ``train.epochs`` is set to the fewest epochs holding ``budget`` steps and
training stops after exactly ``budget`` steps (``train(max_steps=...)``), so the
cosine schedule is identical across settings; in-training evaluation is off
(``train.eval_split: ""``), the final model (``last.pt``) is evaluated. A larger
``--budget`` into the same ``OUT`` extends the runs (bit-exact resume) when the
config is unchanged, i.e. when both budgets need the same number of epochs.

Config. The anchor settings start from ``--config`` (default
``configs/parta2_anchor_synth_small.yaml``); the ``free`` setting takes its ``model``
section from ``configs/parta2_free_synth_small.yaml`` and everything else from the
same base. ``--set`` overrides apply to every setting first, then the setting's own
switches (which therefore always hold), then the budget keys above.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

from parta2.config import apply_overrides, load_yaml
from parta2.errors import ConfigError, Parta2Error
from parta2.machine import cpu_name

__all__ = [
    "PaperRow",
    "Setting",
    "SETTINGS",
    "DEFAULT_SETTINGS",
    "select_settings",
    "setting_config",
    "run_ablation",
    "compare",
    "summary",
    "render_markdown",
    "ablate_from_args",
]

_CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ANCHOR_CONFIG = _CONFIGS / "parta2_anchor_synth_small.yaml"
FREE_CONFIG = _CONFIGS / "parta2_free_synth_small.yaml"
#: the class of the paper's ablation tables
CAR = "Car"


# --------------------------------------------------------------------------- the settings


@dataclass(frozen=True)
class PaperRow:
    """One row of a paper table: Car 3D AP (IoU 0.7, KITTI val, 11 recall positions).

    Attributes:
        table: "Table 2" (LaTeX order) and its label, e.g. "Table 2 (tab:roiaware)".
        row: the row as the paper labels it.
        car_3d: (easy, moderate, hard) AP.
        recall_100: proposal recall with 100 RoIs at 3D IoU 0.7 (Car, moderate), if given.
        other: per other class (easy, moderate, hard) 3D AP (IoU 0.5), if given (Table 6).
    """

    table: str
    row: str
    car_3d: tuple[float, float, float]
    recall_100: float | None = None
    other: dict[str, tuple[float, float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class Setting:
    """One ablation setting.

    Attributes:
        name: the ``--settings`` name (also the run folder).
        description: what it is, in a few words.
        overrides: ``key=value`` switches on top of the base config.
        variant: ``anchor`` or ``free`` (which small config's ``model`` section to start from).
        paper: the paper's row of this setting (None: not in the paper).
        reference: the setting it is compared with (None: it is the reference).
        paper_reference: the paper's row of the reference in the same table.
        default: run when ``--settings`` is not given.
    """

    name: str
    description: str
    overrides: tuple[str, ...] = ()
    variant: str = "anchor"
    paper: PaperRow | None = None
    reference: str | None = None
    paper_reference: PaperRow | None = None
    default: bool = True


# The paper's figures, copied from the tables of shared/paper/part-a2-paper.tex §4.1.
_T2 = "Table 2 (tab:roiaware)"
_T3 = "Table 3 (tab:roisize)"
_T4 = "Table 4 (tab:pa)"
_T6 = "Table 6 (tab:bu_part)"
_T7 = "Table 7 (tab:exp_part)"
_T8 = "Table 8 (tab:nms_score)"
_FULL_AP = (89.47, 79.47, 78.54)  # the same model in Tables 2, 3, 4, 6, 7, 8
FULL_T2 = PaperRow(_T2, "RoI-aware pool, sparse conv", _FULL_AP)
FULL_T3 = PaperRow(_T3, "14x14x14", _FULL_AP)
FULL_T4 = PaperRow(_T4, "14^3, sparse conv, down-sampling", _FULL_AP)
FULL_T6 = PaperRow(_T6, "Part-A2-anchor", _FULL_AP, recall_100=85.58,
                   other={"Cyclist": (88.31, 73.07, 70.20), "Pedestrian": (70.37, 63.84, 57.48)})
FULL_T7 = PaperRow(_T7, "stage I + stage II + part prediction", _FULL_AP, recall_100=84.33)
FULL_T8 = PaperRow(_T8, "3D IoU guided scoring", _FULL_AP)
STAGE1_T7 = PaperRow(_T7, "stage I + part prediction", (88.90, 78.54, 76.44), recall_100=80.99)


def _pool(n: int, ap: tuple[float, float, float]) -> Setting:
    return Setting(f"pool{n}", f"RoI-aware pooling {n}^3 (sparse conv, down-sampling)",
                   (f"model.roi_head.pool_size=[{n},{n},{n}]",), paper=PaperRow(_T3, f"{n}x{n}x{n}", ap),
                   reference="full", paper_reference=FULL_T3, default=False)


SETTINGS: tuple[Setting, ...] = (
    Setting("full", "Part-A2-anchor as in the paper (RoI-aware 14^3, sparse conv, part "
            "supervision, IoU scoring, two stages)", paper=FULL_T2),
    Setting("full_seed1", "the reference with train.seed=1 (seed-to-seed spread)",
            ("train.seed=1",), reference="full"),
    Setting("fixed_pool", "fixed-size RoI pooling (class mean size, 14^3)",
            ("model.roi_head.fixed_size_pooling=true",),
            paper=PaperRow(_T2, "RoI fixed-sized pool, sparse conv", (88.78, 78.61, 78.05)),
            reference="full", paper_reference=FULL_T2),
    Setting("fc", "RoI-aware 14^3 pooling + FC layers instead of sparse convs",
            ("model.roi_head.aggregation=fc",),
            paper=PaperRow(_T2, "RoI-aware pool, FCs", (89.46, 79.32, 78.77)),
            reference="full", paper_reference=FULL_T2),
    Setting("pool7_fc", "RoI-aware 7^3 pooling + FC layers",
            ("model.roi_head.pool_size=[7,7,7]", "model.roi_head.aggregation=fc"),
            paper=PaperRow(_T4, "7^3, FCs", (89.17, 79.11, 78.03)),
            reference="full", paper_reference=FULL_T4, default=False),
    Setting("pool7_conv", "RoI-aware 7^3 pooling + sparse convs, no down-sampling",
            ("model.roi_head.pool_size=[7,7,7]", "model.roi_head.downsample=false"),
            paper=PaperRow(_T4, "7^3, sparse conv", (89.24, 79.21, 78.11)),
            reference="full", paper_reference=FULL_T4, default=False),
    _pool(6, (89.02, 78.85, 78.04)),
    _pool(10, (89.44, 79.15, 78.42)),
    Setting("no_part", "no part-location supervision (canonical coordinates pooled)",
            ("model.use_part_supervision=false",),
            paper=PaperRow(_T7, "stage I + stage II, no part prediction", (89.23, 79.00, 77.66),
                           recall_100=82.92),
            reference="full", paper_reference=FULL_T7),
    Setting("stage1", "stage I only (proposals after NMS are the detections)",
            ("model.stage_one_only=true",), paper=STAGE1_T7,
            reference="full", paper_reference=FULL_T7),
    Setting("stage1_no_part", "stage I only, no part-location supervision",
            ("model.stage_one_only=true", "model.use_part_supervision=false"),
            paper=PaperRow(_T7, "stage I only, no part prediction", (88.48, 77.97, 75.84),
                           recall_100=80.90),
            reference="stage1", paper_reference=STAGE1_T7),
    Setting("cls_score", "classification score instead of IoU-guided scoring",
            ("model.roi_head.score_type=cls",),
            paper=PaperRow(_T8, "classification", (89.13, 78.81, 77.95)),
            reference="full", paper_reference=FULL_T8),
    Setting("free", "Part-A2-free (anchor-free bin-based proposals)", variant="free",
            paper=PaperRow(_T6, "Part-A2-free", (88.48, 78.96, 78.36), recall_100=81.54,
                           other={"Cyclist": (88.18, 73.35, 70.75),
                                  "Pedestrian": (70.73, 64.13, 57.45)}),
            reference="full", paper_reference=FULL_T6),
)
DEFAULT_SETTINGS: tuple[str, ...] = tuple(s.name for s in SETTINGS if s.default)
_BY_NAME = {s.name: s for s in SETTINGS}


def select_settings(names: str | list[str] | None) -> list[Setting]:
    """The settings named (comma-separated string or list; None: :data:`DEFAULT_SETTINGS`)."""
    if names is None or names == "":
        names = list(DEFAULT_SETTINGS)
    elif isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in names if n not in _BY_NAME]
    if unknown:
        raise ConfigError(f"--settings: unknown setting(s) {', '.join(unknown)}; known: "
                          + ", ".join(_BY_NAME))
    return [_BY_NAME[n] for n in dict.fromkeys(names)]


def setting_config(setting: Setting, base_config: str | Path | None = None,
                   overrides: list[str] | tuple[str, ...] = (), budget: int | None = None,
                   train_frames: int | None = None):
    """The validated ``engine.config.Config`` of one setting (module doc, "Config" / "Budget").

    Args:
        base_config: the anchor base YAML (default the small synthetic one).
        overrides: the user's ``--set`` list, applied before the setting's switches.
        budget / train_frames: with both, ``train.epochs`` becomes the fewest epochs
            holding ``budget`` steps of ``train.batch_size`` frames, and in-training
            evaluation is turned off.
    """
    from parta2.engine.config import config_from_dict

    data = load_yaml(base_config or ANCHOR_CONFIG)
    if setting.variant == "free":
        data = dict(data, model=load_yaml(FREE_CONFIG)["model"])
    data = apply_overrides(data, list(overrides) + list(setting.overrides))
    cfg = config_from_dict(data)
    if budget is not None and train_frames is not None:
        per_epoch = max(math.ceil(train_frames / cfg.train.batch_size), 1)
        cfg = config_from_dict(data, [f"train.epochs={max(math.ceil(budget / per_epoch), 1)}",
                                      "train.eval_split=''", "train.eval_every=0"])
    return cfg


# --------------------------------------------------------------------------- running


def _plain(data: Any) -> Any:
    """JSON-normal form of plain config data (tuples -> lists) for comparisons."""
    return json.loads(json.dumps(data))


def _train_frames(data_root: Path) -> int:
    from parta2.data.kitti.dataset import split_dir_and_ids

    return len(split_dir_and_ids(data_root, "train")[1])


def _done_steps(run_dir: Path) -> int:
    from parta2.engine.checkpoint import load_checkpoint

    last = run_dir / "checkpoints" / "last.pt"
    if not last.is_file():
        return 0
    return int((load_checkpoint(last, map_location="cpu").get("progress") or {}).get("step", 0))


class _DropEmptyPartLocs(nn.Module):
    """Eval wrapper: a model without part supervision returns (P, 0) part locations, which
    the part-error accumulator of ``engine.evaluate`` cannot take; they become None (no
    part error) — the same model outputs otherwise."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch):
        dets = self.model(batch)
        for det in dets:
            locs = getattr(det, "point_part_locs", None)
            if locs is not None and locs.shape[-1] == 0:
                det.point_part_locs = None
        return dets


def run_setting(setting: Setting, cfg, data_root: Path, run_dir: Path, budget: int, *,
                device: str | None = None, components=None, progress: bool = True) -> dict:
    """Train ``setting`` for ``budget`` steps (resuming a partial run) and evaluate it on val."""
    from parta2.engine.config import config_to_dict
    from parta2.engine.evaluate import evaluate_model
    from parta2.engine.inference import model_from_checkpoint
    from parta2.engine.train import default_components, train

    comps = components or default_components()
    record_path = run_dir / "ablation_record.json"
    cfg_dict = _plain(config_to_dict(cfg))
    old = json.loads(record_path.read_text()) if record_path.is_file() else {}
    if old.get("config") == cfg_dict and old.get("budget") == budget:
        return old
    saved = run_dir / "config.yaml"
    if saved.is_file() and _plain(load_yaml(saved)) != cfg_dict:
        raise Parta2Error(f"{run_dir} holds a run of another config; remove it or choose "
                          "another --out")
    t0 = time.perf_counter()
    done = _done_steps(run_dir)
    if done > budget:
        raise Parta2Error(f"{run_dir} has trained {done} steps, more than --budget {budget}; "
                          "choose another --out")
    if done < budget:
        train(cfg, data_root, run_dir, resume=done > 0, device=device, components=comps,
              max_steps=budget, progress=progress)
    steps = _done_steps(run_dir)
    if steps < budget:  # Ctrl-C / SIGTERM: train() wrote last.pt and returned early
        raise Parta2Error(f"{setting.name}: training stopped at step {steps} of {budget}; "
                          "run the same command again to resume")
    t_train: float | None = time.perf_counter() - t0
    if old.get("config") == cfg_dict and old.get("steps") == done:  # extends a smaller budget
        t_train += float(old.get("train_seconds") or 0.0)
    elif done == budget:  # trained by an earlier call that did not finish its evaluation
        t_train = None
    model, run_cfg = model_from_checkpoint(run_dir / "checkpoints" / "last.pt", device=device,
                                           build_model=comps.build_model)
    val = comps.build_dataset(run_cfg, data_root, "val", False)
    t1 = time.perf_counter()
    result = evaluate_model(_DropEmptyPartLocs(model), run_cfg, val, out_dir=run_dir / "eval",
                            make_loader=comps.make_loader, batch_size=run_cfg.train.batch_size,
                            num_workers=run_cfg.train.num_workers, progress=progress)
    record = {
        "name": setting.name, "description": setting.description,
        "overrides": list(setting.overrides), "variant": setting.variant,
        "budget": budget, "steps": steps, "train_seconds": t_train,
        "seconds_per_step": t_train / steps if t_train is not None else None,
        "eval_seconds": time.perf_counter() - t1, "val_frames": result.get("num_frames"),
        "seconds_per_frame": result.get("seconds_per_frame"),
        "num_parameters": sum(p.numel() for p in model.parameters()),
        "flat": result.get("flat") or {}, "config": cfg_dict,
    }
    record_path.write_text(json.dumps(record, indent=2, allow_nan=True))
    return record


def run_ablation(data_root: str | Path, out_dir: str | Path, *, budget: int = 600,
                 base_config: str | Path | None = None, settings: str | list[str] | None = None,
                 overrides: list[str] | tuple[str, ...] = (), device: str | None = None,
                 components=None, progress: bool = True, command: str = "") -> dict:
    """Train and evaluate each setting, then write ``ablation.json`` / ``ablation.md`` (module doc).

    Returns:
        the ``ablation.json`` content: ``{"meta", "settings": {name: record}, "comparisons",
        "noise"}``.
    """
    if budget < 1:
        raise ConfigError(f"--budget must be >= 1, got {budget}")
    data_root, out_dir = Path(data_root), Path(out_dir)
    chosen = select_settings(settings)
    n_train = _train_frames(data_root)
    configs = {s.name: setting_config(s, base_config, overrides, budget, n_train) for s in chosen}
    out_dir.mkdir(parents=True, exist_ok=True)
    first = configs[chosen[0].name]
    meta = _meta(data_root, budget, base_config, overrides, first, n_train, command)
    records: dict[str, dict] = {}
    result: dict = {}
    for i, s in enumerate(chosen, 1):
        if progress:
            print(f"[{i}/{len(chosen)}] {s.name}: {s.description} ({budget} steps)", flush=True)
        rec = run_setting(s, configs[s.name], data_root, out_dir / "runs" / s.name, budget,
                          device=device, components=components, progress=progress)
        records[s.name] = rec
        if progress:
            ap = rec["flat"].get(f"{CAR}/AP_R40/3d/moderate")
            print(f"[{i}/{len(chosen)}] {s.name}: Car 3D AP R40 moderate "
                  f"{_f(ap)}, {_f(rec['train_seconds'])} s training", flush=True)
        meta["finished"] = i == len(chosen)
        result = write_outputs(out_dir, meta, _with_others(records, out_dir, budget,
                                                           base_config, overrides, n_train))
    return result


def _with_others(records: dict[str, dict], out_dir: Path, budget: int, base_config,
                 overrides, n_train: int) -> dict[str, dict]:
    """``records`` plus the finished records of other settings in ``OUT/runs`` with the same
    budget and config (another ``parta2 ablate`` into the same ``OUT``), in table order."""
    from parta2.engine.config import config_to_dict

    merged = {}
    for s in SETTINGS:
        if s.name in records:
            merged[s.name] = records[s.name]
            continue
        path = out_dir / "runs" / s.name / "ablation_record.json"
        if not path.is_file():
            continue
        rec = json.loads(path.read_text())
        try:
            cfg = setting_config(s, base_config, overrides, budget, n_train)
        except ConfigError:
            continue
        if rec.get("budget") == budget and rec.get("config") == _plain(config_to_dict(cfg)):
            merged[s.name] = rec
    return merged


def write_outputs(out_dir: Path, meta: dict, records: dict[str, dict]) -> dict:
    """Compare ``records`` and (re)write ``ablation.json`` and ``ablation.md``; returns the json."""
    comparisons, noise = compare(records)
    result = {"meta": meta, "settings": {k: {kk: vv for kk, vv in v.items() if kk != "config"}
                                         for k, v in records.items()},
              "comparisons": comparisons, "noise": noise}
    for name, text in (("ablation.json", json.dumps(result, indent=2, allow_nan=True)),
                       ("ablation.md", render_markdown(result))):
        tmp = out_dir / f"{name}.{os.getpid()}.tmp"  # several ablate processes may share OUT
        tmp.write_text(text + "\n")
        tmp.replace(out_dir / name)
    return result


def _meta(data_root: Path, budget: int, base_config, overrides, cfg, n_train: int,
          command: str) -> dict:
    import torch

    from parta2.data.kitti.dataset import split_dir_and_ids

    try:
        n_val = len(split_dir_and_ids(data_root, "val")[1])
    except (Parta2Error, OSError):
        n_val = None
    cpu = cpu_name()
    return {
        "command": command, "data": str(data_root), "train_frames": n_train, "val_frames": n_val,
        "budget": budget, "batch_size": cfg.train.batch_size, "seed": cfg.train.seed,
        "base_config": str(base_config or ANCHOR_CONFIG), "overrides": list(overrides),
        "machine": f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} "
                   f"({torch.get_num_threads()} threads)",
        "date": time.strftime("%Y-%m-%d %H:%M"), "finished": False,
        "schedule_steps": cfg.train.epochs * max(math.ceil(n_train / cfg.train.batch_size), 1),
    }


# --------------------------------------------------------------------------- comparing


def _metric(rec: dict | None, key: str) -> float | None:
    if rec is None:
        return None
    v = rec.get("flat", {}).get(key)
    return float(v) if v is not None and math.isfinite(float(v)) else None


_METRICS = {  # name in the comparisons -> flat metric key
    "3d_r40": f"{CAR}/AP_R40/3d/moderate",
    "3d_r11": f"{CAR}/AP_R11/3d/moderate",
    "3d05_r40": f"{CAR}@relaxed/AP_R40/3d/moderate",
    "3d05_r11": f"{CAR}@relaxed/AP_R11/3d/moderate",
    "bev_r40": f"{CAR}/AP_R40/bev/moderate",
    "recall": f"recall/{CAR}/0.7/100",
    "recall05": f"recall/{CAR}/0.5/100",
}
_OTHERS = ("Cyclist", "Pedestrian")
#: signal-carrying verdicts (the others say why there is nothing to compare)
_MEASURED = ("same direction", "opposite direction", "within noise")


def _verdict(ours: float | None, paper: float, noise: float | None, both_zero: bool) -> str:
    if ours is None:
        return "not measured"
    if both_zero:
        return "no signal (both 0)"
    if noise is not None and abs(ours) <= noise:
        return "within noise"
    if abs(paper) < 1e-9:
        return "paper: no change; ours moves"
    return "same direction" if (ours > 0) == (paper > 0) else "opposite direction"


def _sentence(c: dict, what: str) -> str:
    p_delta, o_delta, verdict, noise = c["paper_delta"], c["ours_delta"], c["verdict"], c["noise"]
    extra = f" R40, {_d(c['ours_delta_r11'])} R11" if c["ours_delta_r11"] is not None else ""
    ours = (f"we measure {_f(c['ours_reference'])} -> {_f(c['ours_setting'])} "
            f"({_d(o_delta)}{extra})" if o_delta is not None else "we have no number")
    size = ""
    if verdict == "same direction" and abs(p_delta) > 1e-9:
        size = f", {abs(o_delta) / abs(p_delta):.1f}x the paper's size"
    yard = f" (seed spread {noise:.2f})" if noise is not None else " (no seed replicate run)"
    tail = yard if verdict in _MEASURED else ""
    return (f"{what}, {c['label']}: the paper goes {c['paper_reference']:.2f} -> "
            f"{c['paper_setting']:.2f} ({_d(p_delta)}); {ours}: {verdict}{size}{tail}.")


def _quantities(pp: PaperRow, pr: PaperRow) -> list[tuple[str, str, float, float, str, str]]:
    """(label, quantity, paper reference, paper setting, our R40 key, our R11 key or "")."""
    q = [("Car 3D AP moderate (IoU 0.7)", "car_3d", pr.car_3d[1], pp.car_3d[1],
          _METRICS["3d_r40"], _METRICS["3d_r11"]),
         ("Car 3D AP moderate at IoU 0.5 (ours; the paper's Δ is at 0.7)", "car_3d_iou05",
          pr.car_3d[1], pp.car_3d[1], _METRICS["3d05_r40"], _METRICS["3d05_r11"])]
    if pp.recall_100 is not None and pr.recall_100 is not None:
        q += [("Car recall@100 RoIs (IoU 0.7)", "recall", pr.recall_100, pp.recall_100,
               _METRICS["recall"], ""),
              ("Car recall@100 RoIs at IoU 0.5 (ours; the paper's Δ is at 0.7)", "recall_iou05",
               pr.recall_100, pp.recall_100, _METRICS["recall05"], "")]
    for c in _OTHERS:
        if c in pp.other and c in pr.other:
            q.append((f"{c} 3D AP moderate (IoU 0.5)", c.lower() + "_3d", pr.other[c][1],
                      pp.other[c][1], f"{c}/AP_R40/3d/moderate", f"{c}/AP_R11/3d/moderate"))
    return q


def compare(records: dict[str, dict]) -> tuple[list[dict], dict]:
    """Every (setting, reference) pair of ``records`` against the paper, from measured numbers.

    Quantities: Car 3D AP moderate at the paper's IoU 0.7 and, because short runs
    often have no detection at 0.7 yet, at IoU 0.5 (KITTI's relaxed overlap) — its
    direction compared with the paper's 0.7 difference; proposal recall with 100 RoIs
    (IoU 0.7 and 0.5) where the paper gives recall (Tables 6/1, 7); Cyclist and
    Pedestrian 3D AP where it gives them (Table 6).

    Returns:
        (comparisons, noise): one dict per compared quantity with the paper's and our
        values, differences (ours: R40; also R11 for AP), a verdict and a sentence;
        ``noise`` the absolute ``full_seed1 - full`` difference of each quantity's R40
        number (None without the replicate or the number).
    """
    full, rep = records.get("full"), records.get("full_seed1")
    noise: dict[str, float | None] = {}
    out: list[dict] = []
    for s in SETTINGS:
        if s.name not in records or s.paper is None or s.reference is None:
            continue
        ref, rec = records.get(s.reference), records[s.name]
        what = f"{s.name} vs {s.reference} ({s.paper.table})"
        for label, qty, p_ref, p_set, key, key11 in _quantities(s.paper, s.paper_reference):
            if qty not in noise:
                a, b = _metric(full, key), _metric(rep, key)
                noise[qty] = abs(b - a) if a is not None and b is not None else None
            a, b = _metric(ref, key), _metric(rec, key)
            a11, b11 = (_metric(ref, key11), _metric(rec, key11)) if key11 else (None, None)
            delta = b - a if a is not None and b is not None else None
            c = {
                "setting": s.name, "reference": s.reference, "table": s.paper.table,
                "quantity": qty, "label": label, "metric": key, "paper_reference": p_ref,
                "paper_setting": p_set, "paper_delta": p_set - p_ref, "ours_reference": a,
                "ours_setting": b, "ours_delta": delta,
                "ours_delta_r11": b11 - a11 if a11 is not None and b11 is not None else None,
                "noise": noise[qty],
                "verdict": _verdict(delta, p_set - p_ref, noise[qty], a == 0.0 and b == 0.0),
            }
            c["sentence"] = _sentence(c, what)
            out.append(c)
    return out, noise


def summary(comparisons: list[dict]) -> str:
    """One generated sentence: how many comparisons move as the paper's, per quantity."""
    parts = []
    for qty in dict.fromkeys(c["quantity"] for c in comparisons):
        cs = [c for c in comparisons if c["quantity"] == qty]
        counts = {v: sum(c["verdict"] == v for c in cs) for v in dict.fromkeys(
            c["verdict"] for c in cs)}
        parts.append(f"{cs[0]['label']}: " + ", ".join(f"{n} {v}" for v, n in counts.items())
                     + f" (of {len(cs)})")
    return "; ".join(parts) + "." if parts else "No comparison yet."


# --------------------------------------------------------------------------- the report


def _f(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _d(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.2f}"


def render_markdown(result: dict) -> str:
    """``ablation.md`` from an ``ablation.json`` content (pure: numbers in, text out)."""
    meta, records, comps = result["meta"], result["settings"], result["comparisons"]
    car = {c["setting"]: c for c in comps if c["quantity"] == "car_3d"}
    car05 = {c["setting"]: c for c in comps if c["quantity"] == "car_3d_iou05"}
    sched = meta.get("schedule_steps")
    lines = [
        "# Part-A² ablations on the synthetic world",
        "",
        f"Data `{meta['data']}` ({meta['train_frames']} train / {meta['val_frames']} val frames); "
        f"{meta['budget']} training steps per setting (batch {meta['batch_size']}, seed "
        f"{meta['seed']}"
        + (f"; the cosine lr schedule spans {sched} steps, training stops at the budget"
           if sched and sched != meta["budget"] else "")
        + f"); base config `{meta['base_config']}`"
        + (f", `--set {' '.join(meta['overrides'])}`" if meta["overrides"] else "") + ".",
        f"Machine: {meta['machine']}; {meta['date']}."
        + ("" if meta.get("finished") else " **Partial: the ablation is still running.**"),
        "",
        "Paper: Car 3D AP (IoU 0.7), KITTI *val*, moderate, 11 recall positions (the paper's "
        "protocol), tables numbered as in the paper's LaTeX source. Ours: the same metric on "
        "the synthetic val split, R40 (and R11), plus 3D AP at IoU 0.5 (KITTI's relaxed "
        "overlap) because short runs may have no detection at 0.7 yet; BEV is R40 at 0.7; "
        "recall is the stage-I proposal recall with 100 RoIs at 3D IoU 0.7 / 0.5. Δ is "
        "setting − reference of the same table; a verdict compares the sign of our Δ (R40) "
        "with the paper's Δ (at 0.7), \"within noise\" when |Δ| is at most the seed spread "
        "(|full_seed1 − full|).",
        "",
        "| setting | paper row | paper Car 3D mod | paper Δ | ours 3D mod R40 | R11 "
        "| 3D mod @0.5 R40 | BEV mod R40 | recall@100 0.7 / 0.5 | ours Δ R40 (R11) | Δ @0.5 "
        "| verdict 0.7 | verdict @0.5 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rec in records.items():
        s = _BY_NAME.get(name)
        c, c05 = car.get(name), car05.get(name)
        paper = s.paper if s is not None else None
        p_row = f"{paper.table}: {paper.row}" if paper else "—"
        p_ap = f"{paper.car_3d[1]:.2f}" if paper else "—"
        if c is not None:
            p_delta = _d(c["paper_delta"])
            o_delta = f"{_d(c['ours_delta'])} ({_d(c['ours_delta_r11'])})"
            o05 = _d(c05["ours_delta"]) if c05 else "n/a"
            verdict, v05 = c["verdict"], c05["verdict"] if c05 else "n/a"
        elif name == "full_seed1":
            full = records.get("full")

            def spread(key, rec=rec, full=full):
                a, b = _metric(full, key), _metric(rec, key)
                return _d(b - a) if a is not None and b is not None else "n/a"

            p_delta, o_delta, o05 = "—", spread(_METRICS["3d_r40"]), spread(_METRICS["3d05_r40"])
            verdict = v05 = "seed spread"
        else:
            p_delta, o_delta, o05, verdict, v05 = "—", "—", "—", "reference", "reference"
        m = {k: _f(_metric(rec, key)) for k, key in _METRICS.items()}
        lines.append(
            f"| `{name}` | {p_row} | {p_ap} | {p_delta} | {m['3d_r40']} | {m['3d_r11']} "
            f"| {m['3d05_r40']} | {m['bev_r40']} | {m['recall']} / {m['recall05']} "
            f"| {o_delta} | {o05} | {verdict} | {v05} |")
    lines += ["", "Summary (generated): " + summary(comps)]
    lines += ["", "## Row by row", ""]
    lines += [f"- {c['sentence']}" for c in comps] or ["- (no comparison yet)"]
    noise = result.get("noise") or {}
    lines += ["", "Seed spread (|full_seed1 − full|, one pair): "
              + ", ".join(f"{k} {_f(v)}" for k, v in noise.items()) + "."]
    other = [n for n, r in records.items()
             if any(k.startswith(("Pedestrian/", "Cyclist/")) for k in r.get("flat", {}))]
    if other:
        lines += ["", "## Other classes (3D AP moderate, R40; paper Table 6: R11, IoU 0.5)", "",
                  "| setting | Cyclist | Pedestrian | paper Cyclist | paper Pedestrian |",
                  "|---|---|---|---|---|"]
        for n in other:
            s = _BY_NAME.get(n)
            po = s.paper.other if s is not None and s.paper is not None else {}
            if n == "full":
                po = FULL_T6.other
            pc = _f(po["Cyclist"][1]) if "Cyclist" in po else "—"
            pp = _f(po["Pedestrian"][1]) if "Pedestrian" in po else "—"
            lines.append(f"| `{n}` | {_f(_metric(records[n], 'Cyclist/AP_R40/3d/moderate'))} | "
                         f"{_f(_metric(records[n], 'Pedestrian/AP_R40/3d/moderate'))} | {pc} | "
                         f"{pp} |")
    lines += ["", "## Cost", "", "| setting | switches | steps | training s | s/step | "
              "eval s/frame | parameters |", "|---|---|---|---|---|---|---|"]
    for n, r in records.items():
        sw = ", ".join(f"`{o}`" for o in r.get("overrides", [])) or (
            "free model section" if r.get("variant") == "free" else "—")
        if r.get("variant") == "free" and r.get("overrides"):
            sw = "free model section, " + sw
        lines.append(f"| `{n}` | {sw} | {r.get('steps')} | {_f(r.get('train_seconds'))} | "
                     f"{_f(r.get('seconds_per_step'))} | {_f(r.get('seconds_per_frame'))} | "
                     f"{r.get('num_parameters', 'n/a')} |")
    return "\n".join(lines)


def ablate_from_args(args) -> int:
    """``parta2 ablate`` (see ``parta2.cli``)."""
    import shlex
    import sys

    result = run_ablation(
        Path(args.data), Path(args.out), budget=int(args.budget), base_config=args.config,
        settings=args.settings, overrides=list(args.overrides or []),
        device=getattr(args, "device", None),
        command="parta2 " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    print((Path(args.out) / "ablation.md").read_text())
    print(f"wrote {Path(args.out) / 'ablation.md'} and ablation.json "
          f"({len(result['settings'])} settings)")
    return 0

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
called "within noise". ``--seeds 0,1`` trains every chosen setting once per seed
(``runs/<setting>_seed<k>`` for the seeds other than the config's ``train.seed``; ``full``
at seed 1 is ``full_seed1``): each comparison is then the mean of the per-seed pairs,
and a sign that differs between seeds counts as noise (``ablate_report``).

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

Layout: the settings and their paper rows live in ``ablate_settings``, the comparisons
and the Markdown in ``ablate_report``; this module trains and evaluates.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from parta2.config import load_yaml
from parta2.engine.ablate_report import (  # noqa: F401
    compare,
    format_value,
    render_markdown,
    seed_key,
    seed_order,
    split_seed,
    summary,
)
from parta2.engine.ablate_settings import (  # noqa: F401
    _BY_NAME,
    ANCHOR_CONFIG,
    CAR,
    DEFAULT_SETTINGS,
    FREE_CONFIG,
    SETTINGS,
    PaperRow,
    Setting,
    select_settings,
    setting_config,
)
from parta2.engine.build import default_components, model_from_checkpoint
from parta2.engine.checkpoint import load_checkpoint
from parta2.engine.config import config_to_dict
from parta2.engine.evaluate import evaluate_model
from parta2.engine.train import train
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
]


# --------------------------------------------------------------------------- running


def _plain(data: Any) -> Any:
    """JSON-normal form of plain config data (tuples -> lists) for comparisons."""
    return json.loads(json.dumps(data))


def _train_frames(data_root: Path) -> int:
    from parta2.data.kitti.frame import split_dir_and_ids

    return len(split_dir_and_ids(data_root, "train")[1])


def _done_steps(run_dir: Path) -> int:
    last = run_dir / "checkpoints" / "last.pt"
    if not last.is_file():
        return 0
    return int((load_checkpoint(last, map_location="cpu").get("progress") or {}).get("step", 0))


def run_setting(setting: Setting, cfg, data_root: Path, run_dir: Path, budget: int, *,
                device: str | None = None, components=None, progress: bool = True,
                name: str | None = None) -> dict:
    """Train ``setting`` for ``budget`` steps (resuming a partial run) and evaluate it on val.

    ``name``: the record's key (default the setting's name; ``<name>_seed<k>`` for a replicate).
    """
    comps = components or default_components()
    record_path = run_dir / "ablation_record.json"
    cfg_dict = _plain(config_to_dict(cfg))
    old = json.loads(record_path.read_text()) if record_path.is_file() else {}
    if old.get("config") == cfg_dict and old.get("budget") == budget:
        return dict(old, name=name or setting.name)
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
    result = evaluate_model(model, run_cfg, val, out_dir=run_dir / "eval",
                            make_loader=comps.make_loader, batch_size=run_cfg.train.batch_size,
                            num_workers=run_cfg.train.num_workers, progress=progress)
    record = {
        "name": name or setting.name, "description": setting.description,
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


def _seed_override(seed: int) -> str:
    return f"train.seed={seed}"


def _pins_seed(setting: Setting) -> bool:
    return any(o.startswith("train.seed=") for o in setting.overrides)


def _jobs(chosen: list[Setting], seeds: list[int] | None, base_seed: int) -> list[tuple[str, Setting, int | None]]:
    """(record key, setting, seed override or None) of every run, without repeats."""
    jobs: dict[str, tuple[str, Setting, int | None]] = {}
    for s in chosen:
        for k in (seeds or [base_seed]):
            seed = None if k == base_seed or _pins_seed(s) else k
            key = seed_key(s.name, seed)
            jobs.setdefault(key, (key, s, seed))
    return list(jobs.values())


def run_ablation(data_root: str | Path, out_dir: str | Path, *, budget: int = 600,
                 base_config: str | Path | None = None, settings: str | list[str] | None = None,
                 overrides: list[str] | tuple[str, ...] = (), seeds: list[int] | None = None,
                 device: str | None = None, components=None, progress: bool = True,
                 command: str = "") -> dict:
    """Train and evaluate each setting, then write ``ablation.json`` / ``ablation.md`` (module doc).

    Args:
        seeds: ``train.seed`` values to train every setting with (None: the config's only);
            a setting that pins its own seed (``full_seed1``) runs once.

    Returns:
        the ``ablation.json`` content: ``{"meta", "settings": {key: record}, "comparisons",
        "noise"}``; keys are setting names and ``<name>_seed<k>`` for the replicates.
    """
    if budget < 1:
        raise ConfigError(f"--budget must be >= 1, got {budget}")
    if seeds is not None and (not seeds or any(k < 0 for k in seeds)):
        raise ConfigError(f"--seeds must be non-negative integers, got {seeds}")
    data_root, out_dir = Path(data_root), Path(out_dir)
    chosen = select_settings(settings)
    n_train = _train_frames(data_root)
    first = setting_config(chosen[0], base_config, overrides, budget, n_train)
    jobs = _jobs(chosen, seeds, first.train.seed)
    configs = {key: setting_config(s, base_config, list(overrides)
                                   + ([_seed_override(k)] if k is not None else []), budget, n_train)
               for key, s, k in jobs}
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = _meta(data_root, budget, base_config, overrides, first, n_train, command)
    meta["seeds"] = list(seeds) if seeds else [first.train.seed]
    records: dict[str, dict] = {}
    result: dict = {}
    for i, (key, s, _) in enumerate(jobs, 1):
        if progress:
            print(f"[{i}/{len(jobs)}] {key}: {s.description} ({budget} steps)", flush=True)
        rec = run_setting(s, configs[key], data_root, out_dir / "runs" / key, budget,
                          device=device, components=components, progress=progress, name=key)
        records[key] = rec
        if progress:
            ap = rec["flat"].get(f"{CAR}/AP_R40/3d/moderate")
            print(f"[{i}/{len(jobs)}] {key}: Car 3D AP R40 moderate "
                  f"{format_value(ap)}, {format_value(rec['train_seconds'])} s training", flush=True)
        meta["finished"] = i == len(jobs)
        result = write_outputs(out_dir, meta, _with_others(records, out_dir, budget,
                                                           base_config, overrides, n_train))
    return result


_TABLE_INDEX = {s.name: i for i, s in enumerate(SETTINGS)}


def _table_order(key: str) -> tuple[int, int]:
    base, seed = split_seed(key)
    return _TABLE_INDEX.get(base, len(_TABLE_INDEX)), seed_order(seed)


def _with_others(records: dict[str, dict], out_dir: Path, budget: int, base_config,
                 overrides, n_train: int) -> dict[str, dict]:
    """``records`` plus the finished records of other runs in ``OUT/runs`` (settings and
    their ``_seed<k>`` replicates) with the same budget and config (another ``parta2
    ablate`` into the same ``OUT``), in table order: by setting, then seed."""
    merged = dict(records)
    runs = out_dir / "runs"
    for path in sorted(runs.glob("*/ablation_record.json")) if runs.is_dir() else []:
        key = path.parent.name
        if key in merged:
            continue
        base, seed = split_seed(key)
        if key in _BY_NAME:
            setting, extra = _BY_NAME[key], []
        elif seed is not None:  # split_seed only splits off a seed after a setting's name
            setting, extra = _BY_NAME[base], [_seed_override(seed)]
        else:
            continue
        rec = json.loads(path.read_text())
        try:
            cfg = setting_config(setting, base_config, list(overrides) + extra, budget, n_train)
        except ConfigError:
            continue
        if rec.get("budget") == budget and rec.get("config") == _plain(config_to_dict(cfg)):
            merged[key] = dict(rec, name=key)
    return {k: merged[k] for k in sorted(merged, key=_table_order)}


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

    from parta2.data.kitti.frame import split_dir_and_ids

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

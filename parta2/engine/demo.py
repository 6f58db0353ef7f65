"""``parta2 demo`` / ``make demo``: the whole loop on a small synthetic world.

1. ``OUT/data``: a synthetic KITTI-layout dataset (``parta2.data.synthetic``),
   its targets labelled within the config's point cloud range (the others are
   ``DontCare``: ``simulate.restrict_labels``), and its GT-sampling database
   (``parta2.data.database``);
2. ``OUT/run``: a small Part-A² (``configs/parta2_car_synth_demo.yaml``: the paper
   architecture, Car only, a CPU budget) trained on its train split;
3. ``OUT/eval``: ``last.pt`` evaluated on val — KITTI result files,
   ``kitti_table.txt``, ``metrics.json`` (AP, recall, part error);
4. ``OUT/pictures``: BEV pictures and interactive HTML pages of a few val
   frames (``parta2 viz``: points coloured by predicted part location, GT
   boxes green, detections in class colours);
5. a summary: where everything is, the Car 3D AP (R40, moderate) and the time.

``--fast`` is a smoke test of the same path (a few frames, a few steps);
its AP means nothing. The full budget is sized for this project's 2-core
reference machine (``make demo`` <= 15 minutes); see README.md for the
measured time and AP.

A previous demo in ``OUT`` (marked by ``OUT/.parta2-demo``) is replaced;
any other non-empty ``OUT`` is refused.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from parta2.data.database import build_database
from parta2.data.kitti import read_split
from parta2.data.synthetic import generate_dataset
from parta2.engine.build import Components
from parta2.engine.config import load_config
from parta2.engine.evaluate import evaluate_checkpoint, summary_lines
from parta2.engine.inference import Detector
from parta2.engine.launch import train_processes
from parta2.engine.train import train
from parta2.errors import Parta2Error
from parta2.machine import usable_cores
from parta2.viz.pictures import write_pictures
from parta2.viz.sources import viz_frames

__all__ = ["DemoPlan", "FULL", "FAST", "default_processes", "run_demo"]

_MARKER = ".parta2-demo"


@dataclass(frozen=True)
class DemoPlan:
    """Sizes of a demo run."""

    frames: int
    val_fraction: float
    config: str
    overrides: list[str] = field(default_factory=list)
    pictures: int = 4
    seed: int = 0


# The demo config (configs/parta2_car_synth_demo.yaml) holds the budget choices: Car only,
# batch 1 per process, 3 epochs, bf16 sparse GEMMs where the CPU has them, no evaluation
# during training (the demo evaluates last.pt once, afterwards). FULL: 240 training frames x
# 3 epochs = 720 frames, in 360 steps of 2 frames with the default 2 processes; FAST: a
# smoke test.
#: the demo's own GEMM precision (the config keeps float32 for `parta2 train`, where one
#: 2-thread process gains nothing from bf16): bf16 where the CPU has native bf16
DEMO_SPARSE_GEMM = "model.sparse_gemm=auto"
FULL = DemoPlan(frames=270, val_fraction=1 / 9, config="parta2_car_synth_demo.yaml",
                overrides=[DEMO_SPARSE_GEMM])
FAST = DemoPlan(frames=4, val_fraction=0.5, config="parta2_car_synth_demo.yaml",
                overrides=[DEMO_SPARSE_GEMM, "train.epochs=1", "data.point_cloud_range=[0,-10.24,-3,20.48,10.24,1]",
                           "data.max_voxels_train=2000", "data.max_voxels_test=6000",
                           "model.proposal.train.post_max=64", "model.roi_head.roi_per_image=16",
                           "model.proposal.test.post_max=16", "train.precise_bn_batches=2"],
                pictures=1)


def _config_path(name: str) -> Path:
    here = Path(__file__).resolve().parents[2] / "configs" / name
    if not here.is_file():
        raise Parta2Error(f"demo config {here} not found (run the demo from a parta2 checkout)")
    return here


def _prepare_out(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        if not (out / _MARKER).is_file():
            raise Parta2Error(f"{out} exists and is not a previous demo; choose another --out")
        for name in ("data", "run", "eval", "pictures", "kitti_table.txt", "summary.txt"):
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    (out / _MARKER).write_text("parta2 demo output; `parta2 demo` may replace this folder\n")


#: the pictures leave out detections below this score (the evaluation keeps them all):
#: a short run scores RoIs over empty ground ~0.1-0.2, which rank below every true car
#: and cost no AP but would clutter the picture
PICTURE_SCORE_THRESHOLD = 0.3


def _pictures(out: Path, checkpoint: Path, data: Path, plan: DemoPlan) -> list[Path]:
    """BEV pictures (as ``parta2 viz``) of the first val frames with the checkpoint's detections."""
    ids = read_split(data / "ImageSets" / "val.txt")[: plan.pictures]
    detector = Detector.from_checkpoint(checkpoint)
    write_pictures(viz_frames(data, "val", ids, detect=detector.detect,
                              min_score=PICTURE_SCORE_THRESHOLD,
                              point_cloud_range=detector.cfg.data.point_cloud_range),
                   out, html=True)
    return [out / f"{i}_bev.png" for i in ids]


def default_processes() -> int:
    """Training processes of the demo: 2 on a CPU with 2 or more cores (two 1-thread
    processes beat one 2-thread process: ``parta2.engine.launch``), else 1; 1 with CUDA."""
    if torch.cuda.is_available():
        return 1
    return min(2, usable_cores())


def run_demo(out: Path, fast: bool = False, epochs: int | None = None,
             procs: int | None = None, sparse_gemm: str | None = None,
             components: Components | None = None) -> int:
    """Synthesise, train, evaluate and draw (see the module doc); returns 0.

    ``epochs``: training epochs instead of the plan's (the cosine schedule follows the new
    length). The demo's AP grows with the frames it trains on: 1440 frames instead of 720
    gave Car 3D AP 60.9 / 66.7 against 30.8 / 42.3 (seeds 0 / 1) on an AMD Zen 5 before the
    cars had retro-reflectors, 61.1 against 41.7 (seed 0) after (docs/synthetic-data.md).

    ``procs``: training processes (default :func:`default_processes`), each with an equal
    share of the cores; every step then sees ``procs`` frames, so the same epochs take
    ``procs`` times fewer steps. ``sparse_gemm``: the sparse convolutions' GEMM precision
    instead of the demo's ``auto`` (``float32`` won two of three paired runs and lost one, and
    took 1.5x the training time in benchmarks/bench_train_layout.py: docs/synthetic-data.md). ``components``: the model and data
    builders (tests)."""
    plan = FAST if fast else FULL
    procs = default_processes() if procs is None else procs
    if procs < 1:
        raise Parta2Error(f"demo: --procs must be >= 1, got {procs}")
    if procs > 1 and torch.cuda.is_available():
        raise Parta2Error("demo: --procs > 1 trains on the CPU; with CUDA use --procs 1 "
                          "(or torchrun for several GPUs)")
    if epochs is not None:
        if epochs < 1:
            raise Parta2Error(f"demo: --epochs must be >= 1, got {epochs}")
        plan = replace(plan, overrides=[*plan.overrides, f"train.epochs={epochs}"])
    if sparse_gemm is not None:
        plan = replace(plan, overrides=[*plan.overrides, f"model.sparse_gemm={sparse_gemm}"])
    out = Path(out)
    t0 = time.perf_counter()
    _prepare_out(out)
    data = out / "data"
    cfg = load_config(_config_path(plan.config), plan.overrides)
    print(f"[1/4] synthesising {plan.frames} frames -> {data}")
    pcr = cfg.data.point_cloud_range
    generate_dataset(data, frames=plan.frames, seed=plan.seed, val_fraction=plan.val_fraction,
                     progress=True, label_range=(pcr[0], pcr[1], pcr[3], pcr[4]))
    print(build_database(data, split="train", classes=cfg.class_names, progress=False))
    t_data = time.perf_counter() - t0

    threads = max(1, usable_cores() // procs)
    how = (f"{procs} processes x {threads} thread{'s' if threads > 1 else ''}" if procs > 1
           else "1 process")
    print(f"[2/4] training ({plan.config} {' '.join(plan.overrides)}; {how}) -> {out / 'run'}")
    if procs > 1:
        result = train_processes(cfg, data, out / "run", nprocs=procs, threads=threads,
                                 components=components)
    else:
        result = train(cfg, data, out / "run", components=components)
    t_train = time.perf_counter() - t0 - t_data
    checkpoint = result.last_checkpoint

    print(f"[3/4] evaluating {checkpoint.name} on val -> {out / 'eval'}")
    metrics = evaluate_checkpoint(checkpoint, data, "val", out / "eval", device="cpu")
    table = (out / "eval" / "kitti_table.txt")
    if table.is_file():
        shutil.copyfile(table, out / "kitti_table.txt")

    print(f"[4/4] drawing BEV pictures -> {out / 'pictures'}")
    pictures = _pictures(out / "pictures", checkpoint, data, plan)
    total = time.perf_counter() - t0

    ap = metrics["flat"].get("Car/AP_R40/3d/moderate")
    lines = summary_lines(metrics) + [
        "",
        f"parta2 demo{' --fast' if fast else ''}: {plan.frames} synthetic frames, "
        f"{result.step} training step{'' if result.step == 1 else 's'} ({how}), "
        f"{total / 60:.1f} min "
        f"(data {t_data:.0f} s, training {t_train:.0f} s)",
        "Car 3D AP (R40, moderate) on the synthetic val split: "
        + (f"{ap:.2f}" if ap is not None else "n/a"),
        f"dataset:      {data}",
        f"run folder:   {out / 'run'} (config.yaml, log.txt, metrics.jsonl, loss.png)",
        f"checkpoint:   {checkpoint}",
        f"evaluation:   {out / 'eval'} (data/ KITTI results, metrics.json, kitti_table.txt)",
        f"KITTI table:  {out / 'kitti_table.txt'}",
        f"pictures:     {', '.join(str(p) for p in pictures)}",
    ]
    text = "\n".join(lines)
    (out / "summary.txt").write_text(text + "\n")
    print(text)
    return 0

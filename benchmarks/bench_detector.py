"""Benchmark of the whole detector (stage I + stage II) at KITTI scale.

``configs/parta2_anchor_kitti.yaml`` (3 classes, grid 1408 x 1600 x 40, 40 000 test
voxels, 100 test RoIs, 128 training RoIs per frame, RoI-aware pooling 14^3), with
randomly initialised weights (the work per frame does not depend on them, except for
how many RoIs survive the proposal NMS: 100 is the cap, reached here). Data: frames
of the synthetic 64-beam LiDAR world (``parta2.data.synthetic``) written as a KITTI
dataset in a temporary folder and read back by ``KittiDataset`` (FOV crop, range crop,
voxelisation), so "end to end" is points file -> detections.

Figures (medians over the timed frames / steps, after one warm-up):

* ``infer_ms_per_frame[_tN]``: one frame, eval mode, no grad: read + crop +
  voxelise + model -> detections, with N torch threads.
* ``infer_ms_<module>``: the share of each module (forward hooks; ``pool`` is the
  RoI-aware pooling, ``aggregation`` the sparse convs, ``fc`` the shared FC and both
  branches, ``postprocess`` the final NMS).
* ``peak_rss_mb``: peak resident memory of the process (inference and training).
* ``train_s_per_step_b2`` / ``train_s_per_frame``: one Adam step (forward, backward,
  step) at batch 2, augmentation on, GT sampling off (no database).

Targets (issue 8) on the 2-core CPU: inference <= 800 ms/frame, peak RSS <= 3 GB,
training <= 4 s/frame. The machine is shared: figures taken while others run are
noisy (and torch with 2 threads on 2 busy cores can be slower than with 1).

Usage: ``python benchmarks/bench_detector.py [--config CFG] [--frames 3] [--steps 3]
[--threads 1 2] [--set key=value ...]`` (``--steps 0``: inference only; ``--config
configs/openpcdet_parta2_kitti.yaml``: OpenPCDet's architecture, docs/openpcdet.md;
``--checkpoint CKPT``: a trained model and its run config instead of random weights, e.g.
``parta2 demo``'s ``last.pt``: then stage II works on RoIs that sit on the simulated cars,
as it does in use; random weights leave most RoI volumes nearly empty).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from parta2.machine import apply_malloc_policy, apply_openmp_policy

apply_openmp_policy()  # before torch loads: what the parta2 command runs with
apply_malloc_policy()  # what Detector and training run with (PARTA2_MALLOC=system: without)

import torch  # noqa: E402

from parta2.data.dataset import KittiDataset  # noqa: E402
from parta2.data.pipeline import collate  # noqa: E402
from parta2.data.synthetic import generate_dataset  # noqa: E402
from parta2.engine.build import model_from_checkpoint  # noqa: E402
from parta2.engine.config import load_config  # noqa: E402
from parta2.engine.train import build_optimizer  # noqa: E402
from parta2.model import roi_head as roi_head_mod  # noqa: E402
from parta2.model.builder import build_model  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "parta2_anchor_kitti.yaml"
TARGET_INFER_MS = 800.0
TARGET_RSS_MB = 3072.0
TARGET_TRAIN_S_PER_FRAME = 4.0


class ModuleTimer:
    """Wall time of named sub-modules' forwards (hooks) and of wrapped functions."""

    def __init__(self):
        self.total = defaultdict(float)
        self._start: dict[str, float] = {}
        self._handles = []

    def hook(self, name: str, module: torch.nn.Module | None) -> None:
        if module is None:
            return

        def pre(_m, _i):
            self._start[name] = time.perf_counter()

        def post(_m, _i, _o):
            self.total[name] += time.perf_counter() - self._start.pop(name)

        self._handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            self.total[name] += time.perf_counter() - t
            return out

        return timed

    def reset(self) -> None:
        self.total.clear()


def instrument(model) -> ModuleTimer:
    timer = ModuleTimer()
    for name in ("backbone", "point_head", "bev", "rpn", "anchor_head", "free_head",
                 "proposal_layer", "roi_head"):
        timer.hook(name, getattr(model, name, None))
    if model.roi_head is not None:
        timer.hook("aggregation", model.roi_head.aggregation)
        for name in ("shared_fc", "score_fc", "box_fc", "score_out", "box_out"):
            timer.hook(f"fc.{name}", getattr(model.roi_head, name))
        roi_head_mod.pool_rois = timer.wrap("pool", roi_head_mod.pool_rois)
        roi_head_mod.postprocess = timer.wrap("postprocess", roi_head_mod.postprocess)
    return timer


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _sync(device: torch.device) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_inference(model, dataset, cfg, frames: int, timer: ModuleTimer,
                    device: torch.device | None = None) -> dict:
    model.eval()
    totals, parts, dets, rois, voxels = [], defaultdict(list), [], [], []
    for i in range(frames + 1):  # the first one warms up
        timer.reset()
        t0 = time.perf_counter()
        frame = dataset[i % len(dataset)]
        t1 = time.perf_counter()
        batch = collate([frame], cfg.data, training=False).to(device or "cpu")
        _sync(device)
        t2 = time.perf_counter()
        with torch.no_grad():
            out = model(batch)
        _sync(device)
        t3 = time.perf_counter()
        if i == 0:
            continue
        totals.append(t3 - t0)
        parts["read_crop"].append(t1 - t0)
        parts["voxelize_collate"].append(t2 - t1)
        parts["model"].append(t3 - t2)
        for k, v in timer.total.items():
            parts[k].append(v)
        dets.append(len(out[0]))
        rois.append(int(out[0].proposals.shape[0]))
        voxels.append(int(batch.voxel_coords.shape[0]))
    fc = [sum(v) for v in zip(*[parts.pop(k) for k in list(parts) if k.startswith("fc.")])]
    parts["fc"] = fc
    res = {"infer_ms_per_frame": 1000 * statistics.median(totals)}
    for k, v in parts.items():
        res[f"infer_ms_{k}"] = 1000 * statistics.median(v)
    res.update(voxels=statistics.median(voxels), rois=statistics.median(rois),
               detections=statistics.median(dets))
    return res


def bench_training(model, dataset, cfg, steps: int,
                   device: torch.device | None = None) -> dict:
    model.train()
    opt = build_optimizer(model, cfg.train)  # the trainer's (fused Adam where torch has it)
    times = []
    for s in range(steps + 1):
        frames = [dataset[(2 * s) % len(dataset)], dataset[(2 * s + 1) % len(dataset)]]
        batch = collate(frames, cfg.data, training=True,
                        generator=torch.Generator().manual_seed(s)).to(device or "cpu")
        _sync(device)
        t = time.perf_counter()
        losses = model(batch)
        opt.zero_grad(set_to_none=True)
        losses.total.backward()
        opt.step()
        _sync(device)
        if s:
            times.append(time.perf_counter() - t)
    step = statistics.median(times)
    return {"train_s_per_step_b2": step, "train_s_per_frame": step / 2}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3, help="timed inference frames")
    ap.add_argument("--steps", type=int, default=2, help="timed training steps")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--config", default=str(CONFIG), help="run config (default: the paper's)")
    ap.add_argument("--checkpoint", help="trained weights and their config (overrides --config)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (the timings synchronise)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. model.rpn.bf16_autocast=true")
    args = ap.parse_args(argv or [])
    device = torch.device(args.device)
    if args.checkpoint:
        if args.set:
            ap.error("--set applies to --config, not to a --checkpoint's config")
        model, cfg = model_from_checkpoint(args.checkpoint, device)
    else:
        cfg = load_config(args.config, args.set)
        torch.manual_seed(0)
        model = build_model(cfg.model, cfg.data.classes).to(device)
    cfg.data.sampler.enabled = False
    timer = instrument(model)
    n_params = sum(p.numel() for p in model.parameters())
    n_stage2 = sum(p.numel() for p in model.roi_head.parameters())
    result: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "synth"
        generate_dataset(root, frames=max(args.frames, 4) + 1, seed=0, val_fraction=0.0,
                         progress=False)
        eval_ds = KittiDataset(root, "train", cfg=cfg.data, training=False)
        train_ds = KittiDataset(root, "train", cfg=cfg.data, training=True)
        threads_before = torch.get_num_threads()
        per_threads = {}
        for n in args.threads:
            torch.set_num_threads(n)
            r = per_threads[n] = bench_inference(model, eval_ds, cfg, args.frames, timer, device)
            print(f"inference, {n} thread(s): " + ", ".join(
                f"{k}={v:.0f}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()))
            result[f"infer_ms_per_frame_t{n}"] = r["infer_ms_per_frame"]
        best = min(per_threads, key=lambda t: per_threads[t]["infer_ms_per_frame"])
        result.update(per_threads[best])  # the per-module figures of the faster setting
        result["infer_threads"] = best
        result["peak_rss_mb_inference"] = peak_rss_mb()
        torch.set_num_threads(best)
        if args.steps > 0:
            result.update(bench_training(model, train_ds, cfg, args.steps, device))
            result["train_threads"] = best
        torch.set_num_threads(threads_before)
    result["peak_rss_mb"] = peak_rss_mb()
    if device.type == "cuda":
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    result["params_total_M"] = n_params / 1e6
    result["params_stage2_M"] = n_stage2 / 1e6
    result["meets_infer_target"] = result["infer_ms_per_frame"] <= TARGET_INFER_MS
    result["meets_rss_target"] = result["peak_rss_mb"] <= TARGET_RSS_MB
    if "train_s_per_frame" in result:
        result["meets_train_target"] = result["train_s_per_frame"] <= TARGET_TRAIN_S_PER_FRAME
    for k, v in result.items():
        print(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    return result


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])

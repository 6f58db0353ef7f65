"""Cost vs size: inference time and peak memory vs points and classes, anchor vs anchor-free.

The paper's §4.1.8 / Table 9 (tab:exp_params): Part-A²-free generates one box per
foreground point (~16k for a KITTI scene) whatever the number of classes, while
Part-A²-anchor's anchors grow linearly with the classes (70.4k for 1 class, 211.2k for
3); it measured 1.16 GB (free) vs 1.63 GB (anchor) of GPU memory for one scene. This
script measures the same quantities for parta2 on the CPU:

* **points sweep** — 30k, 60k, 120k, 240k points, both variants, 3 classes;
* **classes sweep** — 1 class (Car) vs 3 classes at 60k points, both variants.

Input. One simulated 64-beam frame (``parta2.data.synthetic.simulate_frame(seed=0)``),
its points inside the KITTI range (x 0..70.4, y ±40 m; no camera-FOV crop, as
``Detector.detect`` without a calibration), resampled to the count: a random subset
when the frame has more, otherwise replicated with Gaussian jitter (σ 3 cm in x, y, z)
— the replicas land in new 5 × 5 × 10 cm voxels only partly, so the voxel count grows
more slowly than the point count, and the configs cap it at ``max_voxels_test`` (40 000).

Models. ``configs/parta2_anchor_kitti.yaml`` and ``configs/parta2_free_kitti.yaml``
(the paper's full grid 1408 × 1600 × 40), random weights (seed 0), eval mode;
``Detector.detect`` timed end to end (range crop, voxelisation, stage I, the test
proposal layer — 100 RoIs — and stage II): wall time and the process's CPU time
(``time.process_time``, all threads; far less sensitive than wall time to other jobs
sharing the machine, so ``scaling_time.png`` plots it, wall time dashed). Generated boxes are counted at the input of
the proposal layer (every anchor, or every point). Proposal-head parameters: anchor =
BEV encoder + 2D RPN + anchor head; free = the per-point box head (``free_head``) +
the segmentation/part head (which picks each point's class), so the class-dependent
parameters are in it for both.

Memory. Each configuration runs in a fresh subprocess, which reports its own peak
resident set size from ``/proc/self/status`` ``VmHWM``. Two figures: ``peak_rss`` (the
whole process: Python, torch, the weights, the inference) and ``inference_rss`` — the
peak reached during the forward passes above the RSS just before them (``VmHWM`` is
reset by writing 5 to ``/proc/self/clear_refs`` after the model is built; if the kernel
refuses, it is the peak since start minus that RSS, and the result says so). CPU RSS
is not the paper's GPU memory; the comparison is in the trend.

Repeats: a warm-up pass on a 5k-point subsample (first-call costs), then one timed
pass per configuration (``--repeat N``: the median of N) — a full-grid forward takes
tens of seconds on the 2-core reference machine, so the script takes about 10
minutes with one; figures measured while other jobs share the machine are noisy.

Writes ``benchmarks/scaling_time.png`` and ``benchmarks/scaling_memory.png`` (matplotlib
Agg). Usage: ``python benchmarks/bench_scaling.py [--sizes 30000,60000] [--repeat 2]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CONFIGS = {"anchor": ROOT / "configs" / "parta2_anchor_kitti.yaml",
           "free": ROOT / "configs" / "parta2_free_kitti.yaml"}
SIZES = (30_000, 60_000, 120_000, 240_000)
CLASS_SWEEP_POINTS = 60_000
JITTER_M = 0.03
WARMUP_POINTS = 5_000
#: the paper's Table 9: parameters of the proposal head and generated boxes, per class count
PAPER = {"free": {1: (1_775_269, "~16k"), 3: (1_775_527, "~16k")},
         "anchor": {1: (4_648_588, "70.4k"), 3: (4_662_952, "211.2k")}}
PAPER_GPU_GB = {"free": 1.16, "anchor": 1.63}  # one scene, TITAN Xp, 3 classes


# --------------------------------------------------------------------------- the child


def _status_kb(field: str) -> int | None:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return None


def base_points(seed: int = 0):
    """(N, 4) float32: the simulated frame's points inside the KITTI range (~61k)."""
    import numpy as np

    from parta2.data.synthetic import simulate_frame

    pts = np.asarray(simulate_frame(seed=seed).points, dtype=np.float32)
    keep = (pts[:, 0] >= 0) & (pts[:, 0] < 70.4) & (np.abs(pts[:, 1]) < 40)
    return pts[keep]


def make_points(n: int, seed: int = 0, base=None):
    """(n, 4) float32 points: ``base`` (default :func:`base_points`) subsampled or jittered."""
    import numpy as np

    pts = base_points(seed) if base is None else base
    rng = np.random.default_rng(seed)
    if n <= len(pts):
        return pts[rng.choice(len(pts), n, replace=False)]
    reps = [pts]
    while sum(len(r) for r in reps) < n:
        extra = pts.copy()
        extra[:, :3] += rng.normal(0.0, JITTER_M, (len(pts), 3)).astype(np.float32)
        reps.append(extra)
    return np.concatenate(reps)[:n]


def _proposal_head_params(model) -> int:
    parts = ([model.bev, model.rpn, model.anchor_head] if model.cfg.variant == "anchor"
             else [model.free_head, model.point_head])
    return sum(p.numel() for m in parts for p in m.parameters())


def child(variant: str, num_points: int, classes: int, repeat: int,
          base_file: str | None = None) -> dict:
    """One configuration (run in a fresh process); returns its measurements."""
    import numpy as np
    import torch

    from parta2.engine.config import load_config
    from parta2.engine.inference import Detector
    from parta2.model import build_model

    overrides = [] if classes == 3 else ["data.classes=[Car]"]
    cfg = load_config(CONFIGS[variant], overrides)
    torch.manual_seed(0)
    model = build_model(cfg.model, cfg.class_names).eval()
    det = Detector(model, cfg, device=torch.device("cpu"))
    points = make_points(num_points, base=np.load(base_file) if base_file else None)
    counts: dict[str, int] = {}

    def count_boxes(mod, args):
        counts["boxes"] = int(args[0].shape[0])

    def count_voxels(mod, args):
        counts["voxels"] = int(args[0].shape[0])

    model.proposal_layer.register_forward_pre_hook(count_boxes)
    model.backbone.register_forward_pre_hook(count_voxels)
    rss_before = _status_kb("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")
        hwm_reset = True
    except OSError:
        hwm_reset = False
    times = []
    with torch.no_grad():
        det.detect(points[:: max(len(points) // WARMUP_POINTS, 1)])  # warm-up, small cloud
        cpu = []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            out = det.detect(points)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    peak = _status_kb("VmHWM")
    return {
        "variant": variant, "points": num_points, "classes": classes,
        "voxels": counts.get("voxels"), "generated_boxes": counts.get("boxes"),
        "detections": len(out), "seconds": statistics.median(times), "times": times,
        "cpu_seconds": statistics.median(cpu),
        "peak_rss_mb": peak / 1024, "inference_rss_mb": (peak - rss_before) / 1024,
        "hwm_reset": hwm_reset, "threads": torch.get_num_threads(),
        "proposal_head_params": _proposal_head_params(model),
        "total_params": sum(p.numel() for p in model.parameters()),
    }


# --------------------------------------------------------------------------- the parent


def _one(v: str, n: int, c: int, repeat: int, base_file: str) -> dict:
    r = run_config(v, n, c, repeat, base_file)
    print(f"{v:6s} {c} cls {n // 1000:4d}k pts: {r['voxels']:6d} voxels, "
          f"{r['generated_boxes']:7d} boxes, {r['seconds']:6.2f} s ({r['cpu_seconds']:6.2f} s CPU), "
          f"peak RSS "
          f"{r['peak_rss_mb']:7.0f} MB (forward +{r['inference_rss_mb']:.0f} MB), "
          f"proposal head {r['proposal_head_params']} params", flush=True)
    return r


def run_config(variant: str, num_points: int, classes: int, repeat: int,
               base_file: str) -> dict:
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import bench_scaling as b; "
            "print('RESULT ' + json.dumps(b.child(sys.argv[2], int(sys.argv[3]), "
            "int(sys.argv[4]), int(sys.argv[5]), sys.argv[6])))")
    proc = subprocess.run([sys.executable, "-c", code, str(HERE), variant, str(num_points),
                           str(classes), str(repeat), base_file], capture_output=True, text=True,
                          cwd=ROOT)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{variant} {num_points} {classes}: child failed\n{proc.stderr[-3000:]}")


def plot(results: list[dict], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    colours = {"anchor": "tab:red", "free": "tab:blue"}
    for key, ylabel, name in (("cpu_seconds", "CPU time per frame (s, all threads)",
                               "scaling_time.png"),
                              ("peak_rss_mb", "peak RSS of the process (MB, VmHWM)",
                               "scaling_memory.png")):
        fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2),
                                     gridspec_kw={"width_ratios": [3, 2]})
        for v in ("anchor", "free"):
            rs = sorted((r for r in results if r["variant"] == v and r["classes"] == 3),
                        key=lambda r: r["points"])
            if not rs:
                continue
            ax.plot([r["points"] / 1000 for r in rs], [r[key] for r in rs], "o-",
                    color=colours[v], label=f"Part-A2-{v} (3 classes)")
            second = {"peak_rss_mb": ("inference_rss_mb", "forward increment"),
                      "cpu_seconds": ("seconds", "wall time")}[key]
            ax.plot([r["points"] / 1000 for r in rs], [r[second[0]] for r in rs],
                    "s--", color=colours[v], alpha=0.6, label=f"{v}: {second[1]}")
            for r in rs:
                ax.annotate(f"{r['voxels'] // 1000}k vox", (r["points"] / 1000, r[key]),
                            fontsize=7, xytext=(3, 4), textcoords="offset points")
        ax.set_xlabel("input points (thousands)")
        ax.set_ylabel(ylabel)
        ax.set_title("vs number of points")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        width = 0.38
        for j, v in enumerate(("anchor", "free")):
            for i, c in enumerate((1, 3)):
                r = next((r for r in results if r["variant"] == v and r["classes"] == c
                          and r["points"] == CLASS_SWEEP_POINTS), None)
                if r is None:
                    continue
                x = i + (j - 0.5) * width
                bx.bar(x, r[key], width, color=colours[v], label=v if i == 0 else None)
                bx.annotate(f"{r['generated_boxes'] / 1000:.1f}k boxes", (x, r[key]),
                            ha="center", fontsize=7, xytext=(0, 3), textcoords="offset points")
        bx.set_xticks([0, 1], ["1 class", "3 classes"])
        bx.set_title(f"vs number of classes ({CLASS_SWEEP_POINTS // 1000}k points)")
        bx.legend(fontsize=8)
        fig.suptitle("parta2 inference on the CPU, full KITTI configs, random weights")
        fig.tight_layout()
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def main(sizes: tuple[int, ...] = SIZES, repeat: int = 1, out_dir: Path = HERE) -> dict:
    """Run the sweeps, print a table, draw the PNGs; returns figure name -> value."""
    import tempfile

    import numpy as np

    plan = [(v, n, 3) for n in sizes for v in ("anchor", "free")]
    if CLASS_SWEEP_POINTS in sizes:
        plan += [(v, CLASS_SWEEP_POINTS, 1) for v in ("anchor", "free")]
    results = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        base_file = str(Path(tmp) / "base.npy")
        np.save(base_file, base_points())
        for v, n, c in plan:
            results.append(_one(v, n, c, repeat, base_file))
    pngs = plot(results, out_dir)

    print(f"wrote {', '.join(str(p) for p in pngs)} ({time.perf_counter() - t0:.0f} s)")
    out: dict = {"memory measure": "VmHWM of a fresh subprocess"
                 + ("" if all(r["hwm_reset"] for r in results) else " (HWM reset refused)"),
                 "threads": results[0]["threads"] if results else None}
    for r in results:
        tag = f"{r['variant']} {r['classes']}cls {r['points'] // 1000}k"
        out[f"{tag} time s"] = r["seconds"]
        out[f"{tag} CPU s"] = r["cpu_seconds"]
        out[f"{tag} peak RSS MB"] = r["peak_rss_mb"]
        out[f"{tag} forward RSS MB"] = r["inference_rss_mb"]
        out[f"{tag} voxels"] = r["voxels"]
        out[f"{tag} generated boxes"] = r["generated_boxes"]
    for v in ("anchor", "free"):
        for c in (1, 3):
            r = next((r for r in results if r["variant"] == v and r["classes"] == c), None)
            if r is not None:
                out[f"{v} {c}cls proposal-head params"] = r["proposal_head_params"]
                out[f"{v} {c}cls paper proposal-head params"] = PAPER[v][c][0]
                out[f"{v} {c}cls paper generated boxes"] = PAPER[v][c][1]
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default=",".join(str(s) for s in SIZES))
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args()
    res = main(tuple(int(s) for s in a.sizes.split(",")), a.repeat)
    print(json.dumps(res, indent=1))

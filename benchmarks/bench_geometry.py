"""Geometry benchmark: pairwise 3D IoU, proposal NMS, points-in-boxes (issue 2 targets).

Cases (median wall time of 5 runs after one warm-up, milliseconds):

- ``iou_3d_2000x2000``: pairwise exact 3D IoU of 2 000 x 2 000 car / cyclist /
  pedestrian sized boxes spread uniformly over a 70 m x 80 m scene (target < 1 s).
- ``nms_9000_keep512``: rotated BEV NMS of 9 000 proposals clustered around 30
  objects (centre jitter 0.4 m, size 5 %, heading 0.15 rad, as a trained RPN
  emits them), IoU 0.8, pre_max 9 000, post_max 512 (target < 0.3 s).
- ``points_in_boxes_120k_x100``: first-box index of 120 000 points in 100
  boxes (target < 0.2 s).

Each case runs with torch's default intra-op thread count and with one thread
(``*_1thread``): on a shared machine the 2-thread pool can be much slower than
one thread. Besides wall time, the process CPU time (``*_cpu_ms``) is
recorded: with one thread it is what the wall time would be on an idle core. Usage: ``.venv/bin/python benchmarks/bench_geometry.py``;
``main()`` returns the figures as a dict for ``benchmarks/run_all.py``.
"""

from __future__ import annotations

import math
import statistics
import time

import torch

from parta2.geometry import iou_3d, nms_bev, points_in_boxes

RUNS = 5
TARGETS_MS = {"iou_3d_2000x2000": 1000.0, "nms_9000_keep512": 300.0, "points_in_boxes_120k_x100": 200.0}
_SIZES = torch.tensor([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]])


def scene_boxes(n: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 7) float32 boxes uniformly over x [0, 70], y [-40, 40], mixed classes."""
    cls = torch.multinomial(torch.tensor([0.7, 0.2, 0.1]), n, replacement=True, generator=gen)
    b = torch.empty(n, 7)
    b[:, 0] = torch.rand(n, generator=gen) * 70
    b[:, 1] = torch.rand(n, generator=gen) * 80 - 40
    b[:, 2] = -1.0 + 0.3 * torch.randn(n, generator=gen)
    b[:, 3:6] = _SIZES[cls] * (1 + 0.05 * torch.randn(n, 3, generator=gen))
    b[:, 6] = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
    return b


def clustered_proposals(n: int, objects: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 7) proposals jittered around ``objects`` scene boxes, and (n,) scores."""
    centres = scene_boxes(objects, gen)
    b = centres[torch.randint(0, objects, (n,), generator=gen)].clone()
    b[:, :2] += 0.4 * torch.randn(n, 2, generator=gen)
    b[:, 3:6] *= 1 + 0.05 * torch.randn(n, 3, generator=gen)
    b[:, 6] += 0.15 * torch.randn(n, generator=gen)
    return b, torch.rand(n, generator=gen)


def _median_ms(fn) -> tuple[float, float]:
    """Median wall and process-CPU milliseconds of ``RUNS`` calls after a warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(RUNS):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def main() -> dict:
    gen = torch.Generator().manual_seed(0)
    a, b = scene_boxes(2000, gen), scene_boxes(2000, gen)
    props, scores = clustered_proposals(9000, 30, gen)
    pts = torch.rand(120000, 3, generator=gen) * torch.tensor([70.0, 80.0, 4.0]) + torch.tensor([0, -40.0, -3])
    boxes = scene_boxes(100, gen)
    cases = {
        "iou_3d_2000x2000": lambda: iou_3d(a, b),
        "nms_9000_keep512": lambda: nms_bev(props, scores, 0.8, pre_max=9000, post_max=512),
        "points_in_boxes_120k_x100": lambda: points_in_boxes(pts, boxes),
    }
    results: dict = {}
    threads = torch.get_num_threads()
    for suffix, n_threads in (("", threads), ("_1thread", 1)):
        torch.set_num_threads(n_threads)
        for name, fn in cases.items():
            wall, cpu = _median_ms(fn)
            results[f"{name}{suffix}_ms"] = round(wall, 2)
            results[f"{name}{suffix}_cpu_ms"] = round(cpu, 2)
    torch.set_num_threads(threads)
    results["torch_threads"] = threads
    results["nms_kept"] = int(cases["nms_9000_keep512"]().numel())
    results["iou_nonzero_pairs"] = int((cases["iou_3d_2000x2000"]() > 0).sum())
    print(f"geometry benchmark (median of {RUNS} runs, torch {torch.__version__}, {threads} threads)")
    for name, target in TARGETS_MS.items():
        ms, ms1, cpu1 = results[f"{name}_ms"], results[f"{name}_1thread_ms"], results[f"{name}_1thread_cpu_ms"]
        print(
            f"  {name:26s} {ms:8.1f} ms | 1 thread {ms1:8.1f} ms wall, {cpu1:8.1f} ms cpu"
            f" | target < {target:.0f} ms"
        )
    print(f"  nms kept {results['nms_kept']}, nonzero 3D IoU pairs {results['iou_nonzero_pairs']}")
    return results


if __name__ == "__main__":
    main()

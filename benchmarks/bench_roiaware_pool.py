"""Benchmark of ``parta2.ops.roiaware_pool3d`` at the stage-II working point.

128 RoIs x 20 000 points x 16 channels, pooling grid 14^3, max and avg, forward and
forward + backward; every figure is the median of 5 timed runs after 2 warm-up runs.

The scene is KITTI-like: a front 70 x 80 m field of view seen from a sensor 1.73 m above the
ground; ground returns with density falling off with range, about 20 cars whose points cover
their surfaces with a density falling off as 1/r^2, and clutter (walls, poles, vegetation).
The RoIs cluster around the cars like stage-II samples: half tight proposals (centre jitter
0.3 m, heading jitter 0.15 rad), half loose ones (1 m, any heading), so most car points lie in
several RoIs. Target (issue 8): <= 50 ms forward on the 2-core CPU.

Usage: ``python benchmarks/bench_roiaware_pool.py [--device cuda] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import time

import torch

from parta2.ops import roi_point_pairs, roiaware_pool3d

NUM_ROIS = 128
NUM_POINTS = 20_000
CHANNELS = 16
OUT_SIZE = (14, 14, 14)
NUM_CARS = 20
CAR_SIZE = (3.9, 1.6, 1.56)
SENSOR_HEIGHT = 1.73
TARGET_FORWARD_MS = 50.0


def make_scene(seed: int = 0):
    """(rois (128, 7), points (20000, 3), features (20000, 16)) float32 on the CPU."""
    gen = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=gen)

    def randn(*shape):
        return torch.randn(*shape, generator=gen)

    # cars: range 5..50 m inside the field of view, heading any, on the ground
    r = 5 + 45 * rand(NUM_CARS)
    az = (rand(NUM_CARS) - 0.5) * math.radians(80)
    size = torch.tensor(CAR_SIZE)
    centre = torch.stack(
        [r * torch.cos(az), r * torch.sin(az), torch.full_like(r, -SENSOR_HEIGHT + CAR_SIZE[2] / 2)],
        1,
    )
    heading = (rand(NUM_CARS) * 2 - 1) * math.pi
    cars = torch.cat([centre, size.expand(NUM_CARS, 3), heading[:, None]], 1)  # (20, 7)

    # car points: ~1/r^2 density on the box surface (one random face coordinate pinned)
    per_car = (60_000 / r**2).clamp(40, 900).round().long()
    car_of = torch.repeat_interleave(torch.arange(NUM_CARS), per_car)
    local = rand(car_of.numel(), 3) - 0.5
    face = torch.randint(0, 3, (car_of.numel(),), generator=gen)
    local[torch.arange(local.shape[0]), face] = torch.where(
        rand(local.shape[0]) < 0.5, -0.5, 0.5
    )
    local = local * size + randn(local.shape[0], 3) * 0.02
    c, s = torch.cos(cars[car_of, 6]), torch.sin(cars[car_of, 6])
    car_pts = torch.stack(
        [local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]], 1
    ) + cars[car_of, :3]

    # clutter (walls, poles, vegetation): 15 % of the scan, in clusters
    n_clutter = int(0.15 * NUM_POINTS)
    hubs = torch.stack([rand(40) * 70, rand(40) * 80 - 40], 1)
    hub = torch.randint(0, 40, (n_clutter,), generator=gen)
    clutter = torch.cat(
        [hubs[hub] + randn(n_clutter, 2) * 2.0, rand(n_clutter, 1) * 3.5 - SENSOR_HEIGHT], 1
    )

    # ground: the rest, density ~ 1/r (uniform in range), front field of view
    n_ground = NUM_POINTS - car_pts.shape[0] - n_clutter + NUM_POINTS // 5  # spare for the crop
    gr = 3 + 67 * rand(n_ground)
    gaz = (rand(n_ground) - 0.5) * math.radians(100)
    ground = torch.stack(
        [gr * torch.cos(gaz), gr * torch.sin(gaz), -SENSOR_HEIGHT + randn(n_ground) * 0.03], 1
    )
    points = torch.cat([car_pts, clutter])
    points = points[(points[:, 0] >= 0) & (points[:, 0] <= 70.4) & (points[:, 1].abs() <= 40)]
    ground = ground[(ground[:, 0] <= 70.4) & (ground[:, 1].abs() <= 40)]
    points = torch.cat([points, ground[: NUM_POINTS - points.shape[0]]])
    points = points[torch.randperm(points.shape[0], generator=gen)]  # (20000, 3)

    # RoIs: half tight, half loose, around the cars
    of = torch.arange(NUM_ROIS) % NUM_CARS
    tight = torch.arange(NUM_ROIS) < NUM_ROIS // 2
    jitter_xy = torch.where(tight, 0.3, 1.0)[:, None] * randn(NUM_ROIS, 2)
    jitter_h = torch.where(tight, 0.15 * randn(NUM_ROIS), (rand(NUM_ROIS) * 2 - 1) * math.pi)
    rois = cars[of].clone()
    rois[:, :2] += jitter_xy
    rois[:, 2] += 0.1 * randn(NUM_ROIS)
    rois[:, 3:6] *= 1 + 0.1 * randn(NUM_ROIS, 3)
    rois[:, 6] += jitter_h
    features = randn(points.shape[0], CHANNELS)
    return rois, points, features


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _median_ms(fn, device, repeat: int, warmup: int = 2, clock=time.perf_counter) -> float:
    times = []
    for i in range(warmup + repeat):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = clock()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i >= warmup:
            times.append((clock() - start) * 1e3)
    return statistics.median(times)


def main(device: str = "cpu", repeat: int = 5) -> dict:
    dev = torch.device(device)
    rois, points, features = (t.to(dev) for t in make_scene())
    pairs = roi_point_pairs(rois, points, OUT_SIZE)
    per_point = torch.bincount(pairs.point_index, minlength=points.shape[0])
    stats = {
        "device": str(dev),
        "rois x points x channels": f"{rois.shape[0]} x {points.shape[0]} x {features.shape[1]}",
        "inside (roi, point) pairs": int(pairs.roi_index.numel()),
        "points inside >= 1 RoI": int((per_point > 0).sum()),
        "RoIs per inside point (mean)": float(per_point[per_point > 0].float().mean()),
    }
    result = dict(stats)
    # memory: the first full-size calls raise the process's RSS high-water mark by what they
    # need (output, temporaries, and for the backward the caller's all-ones output gradient)
    roiaware_pool3d(rois[:1], points, features, OUT_SIZE, "max")  # load kernels, small
    rss_0 = _max_rss_mb()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    with torch.no_grad():
        pooled, _ = roiaware_pool3d(rois, points, features, OUT_SIZE, "max")
    del pooled
    rss_1 = _max_rss_mb()
    if dev.type == "cuda":
        result["peak CUDA allocated, max forward MB"] = torch.cuda.max_memory_allocated(dev) / 2**20
        torch.cuda.reset_peak_memory_stats(dev)
    feats = features.clone().requires_grad_(True)
    pooled, _ = roiaware_pool3d(rois, points, feats, OUT_SIZE, "max")
    pooled.backward(torch.ones_like(pooled))
    del pooled, feats
    rss_2 = _max_rss_mb()
    if dev.type == "cuda":
        result["peak CUDA allocated, max forward+backward MB"] = (
            torch.cuda.max_memory_allocated(dev) / 2**20
        )
    else:
        result["peak RSS growth, max forward MB"] = rss_1 - rss_0
        result["peak RSS growth, max forward+backward MB"] = rss_2 - rss_0
    threads = torch.get_num_threads()
    # on a shared machine a multi-threaded run can stall on busy cores; time 1 thread as well
    for num_threads in [threads] + ([1] if dev.type == "cpu" and threads > 1 else []):
        torch.set_num_threads(num_threads)
        suffix = "" if num_threads == threads else f" ({num_threads} thread)"
        for mode in ("max", "avg"):
            feats = features.clone().requires_grad_(True)

            def forward(mode=mode, feats=feats):
                with torch.no_grad():
                    roiaware_pool3d(rois, points, feats, OUT_SIZE, mode)

            def forward_backward(mode=mode, feats=feats):
                feats.grad = None
                pooled, _ = roiaware_pool3d(rois, points, feats, OUT_SIZE, mode)
                pooled.backward(torch.ones_like(pooled))

            result[f"{mode} forward ms{suffix}"] = _median_ms(forward, dev, repeat)
            result[f"{mode} forward+backward ms{suffix}"] = _median_ms(
                forward_backward, dev, repeat
            )
            if num_threads == 1:  # CPU time of one thread: little affected by other load
                result[f"{mode} forward CPU-time ms{suffix}"] = _median_ms(
                    forward, dev, repeat, clock=time.process_time
                )
    torch.set_num_threads(threads)
    pooled, occupied = roiaware_pool3d(rois, points, features, OUT_SIZE, "max")
    result["occupied cells"] = int(occupied.sum())
    result["output MB (pooled + occupied)"] = (
        pooled.numel() * pooled.element_size() + occupied.numel()
    ) / 2**20
    result["peak RSS of the process MB"] = _max_rss_mb()
    result["torch threads"] = threads
    result["target forward ms"] = TARGET_FORWARD_MS
    for suffix in ("", " (1 thread)"):
        if f"max forward ms{suffix}" in result:
            worst = max(result[f"max forward ms{suffix}"], result[f"avg forward ms{suffix}"])
            result[f"meets target{suffix}"] = worst <= TARGET_FORWARD_MS
    for key, value in result.items():
        print(f"{key:>38}: {value:.3f}" if isinstance(value, float) else f"{key:>38}: {value}")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    main(args.device, args.repeat)

"""Benchmark: the Part-A2 sparse UNet (DESIGN.md section 4) on a KITTI-like scan.

    .venv/bin/python benchmarks/bench_sparse.py [--runs 5] [--threads 2] [--no-spconv]
        [--bf16 auto|yes|no]

Input: a simulated 64-beam scan (ground plane with range-dependent density, two
building walls, 22 car / pedestrian / cyclist boxes) cropped to the front 90 deg,
voxelised at 0.05 x 0.05 x 0.1 m in the 41 x 1600 x 1408 grid (~18 000 voxels,
4 channels: mean x, y, z, intensity).

Network (OpenPCDet UNetV2 = Part-A2's backbone, built here so that the benchmark
does not depend on parta2.model): conv_input SubM 4->16, conv1 SubM 16, conv2/3/4
SparseConv stride 2 (16->32, 32->64, 64->64 padding (0,1,1)) + 2 SubM each,
conv_out SparseConv (3,1,1) stride (2,1,1) 64->128, decoder up-blocks 64-64-32-16
(residual lateral block, concat, SubM, channel reduction, inverse conv; the last
block a SubM), BatchNorm1d + ReLU after every convolution.

Each configuration runs in its own subprocess (so peak RSS is its own; with
``OMP_WAIT_POLICY=PASSIVE`` unless the environment sets OpenMP waiting, as the
``parta2`` command does, see ``_omp_env``):
parta2.sparse with ``--threads`` threads and spconv's CPU build with 1 thread
(its only correct setting; it races with more). Forward is timed in eval mode
under ``no_grad``; forward + backward in train mode with loss
``sum(point_features * r) + sum(bev_features * r')``. Medians of ``--runs`` runs
after one warm-up. ``main()`` returns the figures as a dict.

``--bf16`` (default ``auto``: where the CPU has native bf16 dot products,
``parta2.machine.has_native_bf16``) adds parta2.sparse with bfloat16 GEMMs
(``gemm_precision="bfloat16"``: bf16 operands, float32 sums) at ``--threads`` and 1
thread, and its point features' relative error ``|y_bf16 - y_fp32| / |y_fp32|`` (norms,
same weights, computed in the same child).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
import types
from functools import partial

import torch
from torch import nn

from parta2.machine import apply_openmp_policy, has_native_bf16

# (z, y, x) voxels: z [-3, 1] m at 0.1 m (+1 as OpenPCDet), y [-40, 40], x [0, 70.4] at 0.05 m
GRID = (41, 1600, 1408)
VOXEL = (0.05, 0.05, 0.1)  # x, y, z metres
RANGE_MIN = (0.0, -40.0, -3.0)


# ----------------------------------------------------------------------------- input
def simulate_scan(seed: int = 0, beams: int = 64, azimuth_step_deg: float = 0.26) -> torch.Tensor:
    """(P, 4) float32 points x, y, z, intensity of a simulated scan, front 90 deg FOV."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    elev = torch.linspace(math.radians(-24.8), math.radians(2.0), beams, dtype=f64)
    azim = torch.arange(math.radians(-45), math.radians(45), math.radians(azimuth_step_deg),
                        dtype=f64)
    el, az = torch.meshgrid(elev, azim, indexing="ij")
    el = el + 0.002 * torch.randn(el.shape, generator=g, dtype=f64)
    d = torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], -1).reshape(-1, 3)
    origin = torch.tensor([0.0, 0.0, 1.73], dtype=f64)  # sensor 1.73 m above the ground z=0
    t = torch.full((d.shape[0],), float("inf"), dtype=f64)
    down = d[:, 2] < 0
    t[down] = -origin[2] / d[down, 2]  # ground plane: density falls with range
    for wall_y in (11.0, -14.0):  # building fronts, 6 m high
        tw = wall_y / d[:, 1]
        ok = (tw > 0) & (origin[2] + tw * d[:, 2] < 6.0) & (tw < t)
        t = torch.where(ok, tw, t)
    m = 22
    cls = torch.randint(0, 3, (m,), generator=g)
    sizes = torch.tensor([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]], dtype=f64)[cls]
    cx = 5 + 60 * torch.rand(m, generator=g, dtype=f64)
    cy = (torch.rand(m, generator=g, dtype=f64) * 2 - 1) * cx.clamp(max=10.0) * 0.9
    yaw = torch.rand(m, generator=g, dtype=f64) * math.pi
    centre = torch.stack([cx, cy, sizes[:, 2] / 2], -1)
    for i in range(m):  # ray / oriented-box slab test, one box at a time (small memory)
        c, s = math.cos(-float(yaw[i])), math.sin(-float(yaw[i]))
        rel = origin - centre[i]  # ray origin relative to the box centre
        o_box = torch.stack([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        d_box = torch.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
        inv = 1.0 / d_box
        t1 = (-sizes[i] / 2 - o_box) * inv
        t2 = (sizes[i] / 2 - o_box) * inv
        t_in = torch.minimum(t1, t2).amax(1)
        t_out = torch.maximum(t1, t2).amin(1)
        hit = (t_out >= t_in) & (t_in > 0) & (t_in < t)
        t = torch.where(hit, t_in, t)
    t = t * (1 + 0.003 * torch.randn(t.shape, generator=g, dtype=f64))  # range noise
    ok = torch.isfinite(t)
    pts = origin[None] + t[ok, None] * d[ok]
    pts[:, 2] -= origin[2]  # LiDAR frame
    pts = torch.cat([pts, torch.rand(pts.shape[0], 1, generator=g, dtype=f64)], 1)
    keep = ((pts[:, 0] >= 0) & (pts[:, 0] < 70.4) & (pts[:, 1].abs() < 40)
            & (pts[:, 2] >= -3) & (pts[:, 2] < 1))
    return pts[keep].float()


def voxelize(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean features (V, 4) and int32 indices (V, 4) [b=0, z, y, x] of the occupied voxels."""
    cell = ((points[:, :3] - torch.tensor(RANGE_MIN)) / torch.tensor(VOXEL)).floor().long()
    d, h, w = GRID
    key = (cell[:, 2] * h + cell[:, 1]) * w + cell[:, 0]
    uniq, inv = torch.unique(key, return_inverse=True)
    feats = torch.zeros(uniq.numel(), 4).index_add_(0, inv, points)
    feats /= torch.bincount(inv, minlength=uniq.numel()).clamp(min=1)[:, None].float()
    z, y, x = uniq // (h * w), (uniq // w) % h, uniq % w
    idx = torch.stack([torch.zeros_like(z), z, y, x], 1).int()
    return feats, idx


# ----------------------------------------------------------------------------- network
def build_unet(lib: types.SimpleNamespace, input_channels: int = 4) -> nn.Module:
    """OpenPCDet's UNetV2 (Part-A2 backbone) written against ``lib`` (parta2.sparse or spconv)."""
    norm_fn = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)

    def block(cin, cout, k, indice_key, stride=1, padding=0, conv_type="subm"):
        if conv_type == "subm":
            conv = lib.SubMConv3d(cin, cout, k, bias=False, indice_key=indice_key)
        elif conv_type == "spconv":
            conv = lib.SparseConv3d(cin, cout, k, stride=stride, padding=padding, bias=False,
                                    indice_key=indice_key)
        else:
            conv = lib.SparseInverseConv3d(cin, cout, k, indice_key=indice_key, bias=False)
        return lib.SparseSequential(conv, norm_fn(cout), nn.ReLU())

    class BasicBlock(lib.SparseModule):
        def __init__(self, planes, indice_key):
            super().__init__()
            self.conv1 = lib.SubMConv3d(planes, planes, 3, padding=1, bias=False,
                                        indice_key=indice_key)
            self.bn1 = norm_fn(planes)
            self.conv2 = lib.SubMConv3d(planes, planes, 3, padding=1, bias=False,
                                        indice_key=indice_key)
            self.bn2 = norm_fn(planes)

        def forward(self, x):
            out = self.conv1(x)
            out = out.replace_feature(torch.relu(self.bn1(out.features)))
            out = self.conv2(out)
            return out.replace_feature(torch.relu(self.bn2(out.features) + x.features))

    class UNetV2(nn.Module):
        def __init__(self):
            super().__init__()
            S = lib.SparseSequential
            self.conv_input = S(lib.SubMConv3d(input_channels, 16, 3, padding=1, bias=False,
                                               indice_key="subm1"), norm_fn(16), nn.ReLU())
            self.conv1 = S(block(16, 16, 3, "subm1"))
            self.conv2 = S(block(16, 32, 3, "spconv2", 2, 1, "spconv"),
                           block(32, 32, 3, "subm2"), block(32, 32, 3, "subm2"))
            self.conv3 = S(block(32, 64, 3, "spconv3", 2, 1, "spconv"),
                           block(64, 64, 3, "subm3"), block(64, 64, 3, "subm3"))
            self.conv4 = S(block(64, 64, 3, "spconv4", 2, (0, 1, 1), "spconv"),
                           block(64, 64, 3, "subm4"), block(64, 64, 3, "subm4"))
            self.conv_out = S(lib.SparseConv3d(64, 128, (3, 1, 1), stride=(2, 1, 1), padding=0,
                                               bias=False, indice_key="spconv_down2"),
                              norm_fn(128), nn.ReLU())
            self.conv_up_t4, self.conv_up_m4 = BasicBlock(64, "subm4"), block(128, 64, 3, "subm4")
            self.inv4 = block(64, 64, 3, "spconv4", conv_type="inverse")
            self.conv_up_t3, self.conv_up_m3 = BasicBlock(64, "subm3"), block(128, 64, 3, "subm3")
            self.inv3 = block(64, 32, 3, "spconv3", conv_type="inverse")
            self.conv_up_t2, self.conv_up_m2 = BasicBlock(32, "subm2"), block(64, 32, 3, "subm2")
            self.inv2 = block(32, 16, 3, "spconv2", conv_type="inverse")
            self.conv_up_t1, self.conv_up_m1 = BasicBlock(16, "subm1"), block(32, 16, 3, "subm1")
            self.conv5 = S(block(16, 16, 3, "subm1"))

        @staticmethod
        def up_block(lateral, bottom, conv_t, conv_m, conv_inv):
            t = conv_t(lateral)
            x = t.replace_feature(torch.cat([bottom.features, t.features], 1))
            m = conv_m(x)
            n, c = x.features.shape
            reduced = x.features.view(n, m.features.shape[1], -1).sum(2)  # channel pairs summed
            return conv_inv(m.replace_feature(m.features + reduced))

        def forward(self, x):
            x = self.conv_input(x)
            x1 = self.conv1(x)
            x2 = self.conv2(x1)
            x3 = self.conv3(x2)
            x4 = self.conv4(x3)
            bev = self.conv_out(x4)
            u4 = self.up_block(x4, x4, self.conv_up_t4, self.conv_up_m4, self.inv4)
            u3 = self.up_block(x3, u4, self.conv_up_t3, self.conv_up_m3, self.inv3)
            u2 = self.up_block(x2, u3, self.conv_up_t2, self.conv_up_m2, self.inv2)
            u1 = self.up_block(x1, u2, self.conv_up_t1, self.conv_up_m1, self.conv5)
            return u1, bev, (x1, x2, x3, x4)

    return UNetV2()


def _lib(name: str) -> types.SimpleNamespace:
    if name == "spconv":
        import spconv.pytorch as spc

        return types.SimpleNamespace(
            SubMConv3d=spc.SubMConv3d, SparseConv3d=spc.SparseConv3d,
            SparseInverseConv3d=spc.SparseInverseConv3d, SparseSequential=spc.SparseSequential,
            SparseModule=spc.SparseModule,
            tensor=lambda f, i: spc.SparseConvTensor(f, i, list(GRID), 1))
    import parta2.sparse as ps

    return types.SimpleNamespace(
        SubMConv3d=ps.SubMConv3d, SparseConv3d=ps.SparseConv3d,
        SparseInverseConv3d=ps.SparseInverseConv3d, SparseSequential=ps.SparseSequential,
        SparseModule=ps.SparseModule, tensor=lambda f, i: ps.SparseTensor(f, i, GRID, 1))


# ----------------------------------------------------------------------------- measurement
def _median_ms(fn, runs: int) -> tuple[float, list[float]]:
    fn()  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), times


def run_config(backend: str, threads: int, runs: int, backward: bool = True) -> dict:
    """Time one backend (``"torch"``, ``"torch_bf16"``, ``"spconv"``) in this process;
    returns figures (ms, MB)."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    lib = _lib("spconv" if backend == "spconv" else "torch")
    feats, idx = voxelize(simulate_scan())
    net = build_unet(_lib("torch"))
    if backend == "spconv":  # same weights: both use the (Cout, kz, ky, kx, Cin) layout
        state = net.state_dict()
        net = build_unet(lib)
        net.load_state_dict(state)
    result = {"backend": backend, "threads": threads, "voxels": int(idx.shape[0])}
    if backend == "torch_bf16":
        from parta2.sparse import set_gemm_precision

        net.eval()
        with torch.no_grad():
            ref = net(lib.tensor(feats, idx))[0].features
            set_gemm_precision(net, "bfloat16")
            low = net(lib.tensor(feats, idx))[0].features
        result["rel_error_vs_fp32"] = float((low - ref).norm() / ref.norm())
        del ref, low

    def forward():
        with torch.no_grad():
            return net(lib.tensor(feats, idx))

    net.eval()
    u1, bev, levels = forward()
    result["sites_per_level"] = [int(t.features.shape[0]) for t in levels]
    result["bev_sites"] = int(bev.features.shape[0])
    result["point_feature_checksum"] = float(u1.features.double().abs().sum())
    result["forward_ms"], result["forward_runs_ms"] = _median_ms(forward, runs)
    out_shape, bev_shape = u1.features.shape, bev.features.shape
    del u1, bev, levels  # their rulebook caches would stay alive during training

    if backward:
        net.train()
        r1 = torch.randn(out_shape, generator=torch.Generator().manual_seed(1))
        r2 = torch.randn(bev_shape, generator=torch.Generator().manual_seed(2))

        def step():
            net.zero_grad(set_to_none=True)
            out, bev_out, _ = net(lib.tensor(feats, idx))
            loss = (out.features * r1).sum() + (bev_out.features * r2).sum()
            loss.backward()

        try:
            result["fwd_bwd_ms"], result["fwd_bwd_runs_ms"] = _median_ms(step, runs)
        except Exception as exc:  # spconv's CPU backward needs CUDA
            result["fwd_bwd_ms"] = None
            result["fwd_bwd_error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return result


def _omp_env() -> dict:
    """OpenMP waiting for the children: what the ``parta2`` command runs with
    (``parta2.machine.apply_openmp_policy``: passive waiting unless the caller's environment
    chooses), so the figures are a user's. libgomp's default spin made 2-thread runs beside a
    busy process slower than 1 thread (forward 1468 vs 804 ms; ``GOMP_SPINCOUNT=20000``,
    used here before, 2201 ms); passive waiting gives 853 ms (RESULTS.md notes)."""
    env: dict[str, str] = dict(os.environ)
    return apply_openmp_policy(env)


def _omp_setting() -> str:
    env = {**_omp_env(), **{k: os.environ[k] for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
                            if k in os.environ}}
    return " ".join(f"{k}={v}" for k, v in sorted(env.items())) or "libgomp default"


def _child(backend: str, threads: int, runs: int) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", backend,
           "--threads", str(threads), "--runs", str(runs)]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    env.update(_omp_env())
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"backend": backend, "threads": threads,
                "error": (proc.stderr.strip().splitlines() or ["no output"])[-1][:300]}
    return json.loads(lines[-1])


#: backend -> (table name, figure-key prefix)
_LABELS = {"torch": ("parta2.sparse", "parta2"), "torch_bf16": ("parta2.sparse bf16", "parta2 bf16"),
           "spconv": ("spconv (CPU)", "spconv")}


def _spconv_installed() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except Exception:
        return False
    return True


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; ``argv`` as the command line (``None``: defaults). Returns a flat dict
    of figures (name -> value) for ``benchmarks/run_all.py``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-spconv", action="store_true")
    p.add_argument("--bf16", choices=["auto", "yes", "no"], default="auto",
                   help="also time bfloat16 GEMMs (auto: where the CPU has native bf16)")
    p.add_argument("--child", choices=["torch", "torch_bf16", "spconv"], help=argparse.SUPPRESS)
    args = p.parse_args([] if argv is None else argv)
    if args.child:
        print(json.dumps(run_config(args.child, args.threads, args.runs)))
        return {}
    configs = [("torch", args.threads)]
    if args.threads != 1:
        configs.append(("torch", 1))
    if args.bf16 == "yes" or (args.bf16 == "auto" and has_native_bf16()):
        configs.append(("torch_bf16", args.threads))
        if args.threads != 1:
            configs.append(("torch_bf16", 1))
    if not args.no_spconv and _spconv_installed():
        configs.append(("spconv", 1))
    load = os.getloadavg()
    runs = [_child(b, t, args.runs) for b, t in configs]
    load_after = os.getloadavg()
    print(f"Part-A2 UNet, KITTI-like scan; load average before {load[0]:.2f}, "
          f"after {load_after[0]:.2f} on {os.cpu_count()} cores (shared machine: noisy figures); "
          f"{_omp_setting()}")
    first = runs[0]
    if "voxels" in first:
        print(f"voxels {first['voxels']}, sites per encoder level {first['sites_per_level']}, "
              f"BEV sites {first['bev_sites']}")
    print(f"{'backend':<20}{'threads':>8}{'forward ms':>12}{'fwd+bwd ms':>12}{'peak RSS MB':>13}")
    figures: dict = {"voxels": first.get("voxels"), "load_avg_before": round(load[0], 2),
                     "load_avg_after": round(load_after[0], 2),
                     "OpenMP": _omp_setting()}
    for r in runs:
        name, tag = _LABELS[r["backend"]]
        tag = f"{tag} {r['threads']}T"
        if "error" in r:
            print(f"{name:<20}{r['threads']:>8}  error: {r['error']}")
            figures[f"{tag} error"] = r["error"]
            continue
        fb = f"{r['fwd_bwd_ms']:.0f}" if r.get("fwd_bwd_ms") is not None else "failed"
        print(f"{name:<20}{r['threads']:>8}{r['forward_ms']:>12.0f}{fb:>12}"
              f"{r['peak_rss_mb']:>13.0f}")
        if "rel_error_vs_fp32" in r:
            figures[f"{tag} rel error vs fp32"] = float(f"{r['rel_error_vs_fp32']:.2e}")
        figures[f"{tag} forward ms"] = round(r["forward_ms"], 1)
        figures[f"{tag} fwd+bwd ms"] = (round(r["fwd_bwd_ms"], 1)
                                        if r.get("fwd_bwd_ms") is not None else "failed")
        figures[f"{tag} peak RSS MB"] = round(r["peak_rss_mb"])
        if r.get("fwd_bwd_error"):
            print(f"    backward: {r['fwd_bwd_error']}")
            figures[f"{tag} backward error"] = r["fwd_bwd_error"]
    errs = [r["rel_error_vs_fp32"] for r in runs if "rel_error_vs_fp32" in r]
    if errs:
        print(f"bf16 GEMMs: point features |y_bf16 - y_fp32| / |y_fp32| = {max(errs):.1e}")
    sums = {r["backend"]: r.get("point_feature_checksum") for r in runs if "error" not in r}
    if "torch" in sums and "spconv" in sums:
        rel = abs(sums["torch"] - sums["spconv"]) / max(abs(sums["spconv"]), 1e-12)
        print(f"same weights, |point features| sums agree to {rel:.1e} (relative)")
        figures["torch vs spconv output checksum rel diff"] = float(f"{rel:.2e}")
    return figures


if __name__ == "__main__":
    main(sys.argv[1:])

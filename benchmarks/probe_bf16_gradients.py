"""Probe: one training batch's gradients with float32 and with bf16 sparse GEMMs, per module.

    .venv/bin/python benchmarks/probe_bf16_gradients.py DATA [--checkpoint last.pt]
                                                        [--batches 3] [--set KEY=VALUE ...]

DATA: a synthetic dataset as ``parta2 demo`` writes it (its train split and GT database);
the model is ``configs/parta2_car_synth_demo.yaml`` (``--set`` overrides), with the weights of
``--checkpoint`` (e.g. the demo's ``run/checkpoints/last.pt``) or fresh ones. For each batch
the training forward and backward run three times from the same weights, BatchNorm
statistics and random state: float32, float32 again (must repeat bitwise) and
``model.sparse_gemm=bfloat16``. Printed per top-level module: the relative difference
``|g_bf16 - g_fp32| / |g_fp32|`` of its gradient and the cosine between them, and whether
the proposals that stage II samples its RoIs from came out the same (how many float32
proposals have no bf16 one within 2 cm / 0.02 rad): a different proposal set means stage
II trained on other samples, as with another seed, not a rounding error.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from parta2.engine.build import default_components  # noqa: E402
from parta2.engine.config import load_config  # noqa: E402
from parta2.engine.train import _Trainer  # noqa: E402
from parta2.machine import cpu_name  # noqa: E402
from parta2.model import roi_head as roi_head_module  # noqa: E402
from parta2.sparse import set_gemm_precision  # noqa: E402

CONFIG = ROOT / "configs" / "parta2_car_synth_demo.yaml"
GROUPS = ("backbone", "bev", "rpn", "point_head", "anchor_head", "roi_head.aggregation",
          "roi_head.shared_fc", "roi_head.score", "roi_head.box")


def _unmatched(a: torch.Tensor, b: torch.Tensor) -> int:
    """Boxes of ``a`` (N, 7) with no box of ``b`` within 2 cm / 0.02 rad in every parameter:
    other boxes, not the same ones rounded differently."""
    if len(b) == 0:
        return len(a)
    far = (a[:, None, :] - b[None, :, :]).abs().amax(dim=2).min(dim=1).values
    return int((far > 0.02).sum())


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path)
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--batches", type=int, default=3)
    p.add_argument("--set", nargs="*", default=[])
    args = p.parse_args(argv)
    cfg = load_config(CONFIG, ["train.plot=false", *args.set])
    trainer = _Trainer(cfg, args.data, Path(tempfile.mkdtemp()) / "run", default_components(),
                       "cpu", False)
    trainer.build()
    model = trainer.model
    if args.checkpoint is not None:
        state = torch.load(args.checkpoint, map_location="cpu", weights_only=False)["model"]
        model.load_state_dict(state)
    model.train()
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    seen: list = []
    model.roi_head.register_forward_pre_hook(lambda mod, a: seen.append(a[1].rois[a[1].valid].detach()))
    sampled: list = []
    sample = roi_head_module.sample_rois_for_batch

    def recording_sample(*a, **kw):
        targets = sample(*a, **kw)
        sampled.append(targets.rois.detach())
        return targets

    roi_head_module.sample_rois_for_batch = recording_sample

    def run(batch, precision: str, seed: int):
        stats = [(b.running_mean.clone(), b.running_var.clone(), b.num_batches_tracked.clone())
                 for b in bns]
        set_gemm_precision(model, precision)
        torch.manual_seed(seed)
        model.zero_grad(set_to_none=True)
        losses = model(batch)
        losses.total.backward()
        for b, (m, v, n) in zip(bns, stats, strict=True):
            b.running_mean.copy_(m)
            b.running_var.copy_(v)
            b.num_batches_tracked.copy_(n)
        grads = {k: q.grad.detach().clone() for k, q in model.named_parameters()
                 if q.grad is not None}
        return float(losses.total.detach()), grads, (seen.pop(), sampled.pop())

    print(f"CPU: {cpu_name()}; torch {torch.__version__}; checkpoint {args.checkpoint}")
    out: dict = {}
    loader = iter(trainer.loader)
    for i in range(args.batches):
        batch = next(loader)
        l32, g32, (r32, s32) = run(batch, "float32", i)
        l32b, g32b, _ = run(batch, "float32", i)
        lbf, gbf, (rbf, sbf) = run(batch, "bfloat16", i)
        same_rois = r32.shape == rbf.shape and bool(torch.equal(r32, rbf))
        unmatched = _unmatched(r32, rbf)
        print(f"batch {i}: loss float32 {l32:.5f} (again {l32b:.5f}), bf16 {lbf:.5f}; "
              f"proposals {r32.shape[0]} / {rbf.shape[0]}, "
              f"{'the same' if same_rois else f'{unmatched} of the float32 ones not in bf16'}; "
              f"sampled RoIs {s32.shape[0]} / {sbf.shape[0]}, {_unmatched(s32, sbf)} of the "
              "float32 ones not in bf16")
        for group in (*GROUPS, ""):
            names = [k for k in g32 if k.startswith(group)]
            if not names:
                continue
            a = torch.cat([g32[k].flatten() for k in names]).double()
            b = torch.cat([gbf[k].flatten() for k in names]).double()
            again = torch.cat([g32b[k].flatten() for k in names]).double()
            rel = float((a - b).norm() / a.norm())
            cos = float(torch.nn.functional.cosine_similarity(a, b, dim=0))
            repeat = float((a - again).norm() / a.norm())
            print(f"  {group or 'all':22s} {a.numel():9d} weights: rel. diff {rel:.4f}, "
                  f"cos {cos:.5f} (float32 again: {repeat:.1e})")
            out[f"batch{i}/{group or 'all'}/rel_diff"] = rel
        out[f"batch{i}/same_rois"] = same_rois
    return out


if __name__ == "__main__":
    main()

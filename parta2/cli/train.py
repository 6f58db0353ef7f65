"""``parta2 train``: the run config from ``--config`` and ``--set``, then ``engine.train.train``."""

from __future__ import annotations

from pathlib import Path

from parta2.engine.config import load_config
from parta2.engine.train import train


def train_from_args(args) -> int:
    """``parta2 train`` (arguments: see ``parta2.cli.build_parser``)."""
    overrides = list(args.overrides or [])
    if args.epochs is not None:
        overrides.append(f"train.epochs={args.epochs}")
    if args.batch_size is not None:
        overrides.append(f"train.batch_size={args.batch_size}")
    if getattr(args, "point_dims", None) is not None:
        overrides.append(f"data.point_dims={args.point_dims}")
    if getattr(args, "intensity_max", None) is not None:
        overrides.append(f"data.intensity_max={args.intensity_max}")
    cfg = load_config(args.config, overrides)
    result = train(cfg, Path(args.data), Path(args.out), resume=args.resume, device=args.device)
    if result.finished and result.rank == 0:
        print(f"run folder: {result.run_dir}  (last: {result.last_checkpoint}"
              + (f", best: {result.best_checkpoint})" if result.best_checkpoint else ")"))
    return 0

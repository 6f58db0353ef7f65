"""``parta2 evaluate``: a checkpoint over a split (``engine.evaluate.evaluate_checkpoint``)."""

from __future__ import annotations

from pathlib import Path

from parta2.engine.evaluate import evaluate_checkpoint, summary_lines


def evaluate_from_args(args) -> int:
    """``parta2 evaluate`` (arguments: see ``parta2.cli.build_parser``)."""
    out = Path(args.out)
    result = evaluate_checkpoint(args.checkpoint, Path(args.data), args.split, out,
                                 device=args.device)
    print("\n".join(summary_lines(result)))
    print(f"results: {out / 'data'}  metrics: {out / 'metrics.json'}")
    return 0

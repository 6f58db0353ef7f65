"""``parta2 evaluate``: a checkpoint over a split (``engine.evaluate.evaluate_checkpoint``)."""

from __future__ import annotations

from pathlib import Path

from parta2.engine.evaluate import evaluate_checkpoint, summary_lines
from parta2.errors import DataFormatError


def evaluate_from_args(args) -> int:
    """``parta2 evaluate`` (arguments: see ``parta2.cli.build_parser``).

    The split's files are checked before the model loads (``check_split_inputs``);
    a run in which no frame could be read is an error, not an empty table.
    """
    out = Path(args.out)
    data = {k: v for k, v in (("point_dims", getattr(args, "point_dims", None)),
                              ("intensity_max", getattr(args, "intensity_max", None)))
            if v is not None}
    extra = {"data_overrides": data} if data else {}
    if getattr(args, "sparse_gemm", None):
        extra["sparse_gemm"] = args.sparse_gemm
    result = evaluate_checkpoint(args.checkpoint, Path(args.data), args.split, out,
                                 device=args.device, **extra)
    if not result["num_frames"]:
        raise DataFormatError(f"split {args.split!r} of {args.data}: every frame was skipped "
                              "as bad (data.skip_bad_frames); nothing was evaluated")
    print("\n".join(summary_lines(result)))
    if result.get("kitti") is None and not result.get("lidar"):
        print(f"split {args.split!r} has no labels: result files written, no KITTI metric")
    print(f"results: {out / 'data'}  metrics: {out / 'metrics.json'}")
    return 0

"""What a checkpoint learnt about headings and sizes on a synthetic split.

Runs ``parta2 evaluate`` (``engine.evaluate.evaluate_checkpoint``) of CHECKPOINT on
``--split`` (default val) of the KITTI-layout dataset DATA unless ``--det`` names a
result folder already written, then prints ``parta2.eval.heading_size.report_folders``:
the median heading error of the matched Cars, the share pointing backwards, the ratio of
the predicted l / w / h standard deviations to the labels' (target >= 0.5) and the Car 3D
AP (R40, moderate, IoU 0.7). Writes ``heading_size.json`` into ``--out``.

Usage: ``python benchmarks/world_eval.py CHECKPOINT DATA [--split val] [--out DIR]
[--det DIR] [--cls Car]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from parta2.eval.heading_size import report_folders


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument("--split", default="val")
    p.add_argument("--out", type=Path, default=None, help="default: CHECKPOINT's folder/world_eval")
    p.add_argument("--det", type=Path, default=None, help="KITTI result folder already written")
    p.add_argument("--cls", default="Car")
    args = p.parse_args(argv)
    out = args.out or args.checkpoint.parent / "world_eval"
    det = args.det
    if det is None:
        from parta2.engine.evaluate import evaluate_checkpoint

        evaluate_checkpoint(args.checkpoint, args.data, args.split, out, device="cpu")
        det = out / "data"
    result = report_folders(args.data / "training" / "label_2", det,
                            args.data / "ImageSets" / f"{args.split}.txt", cls=args.cls)
    out.mkdir(parents=True, exist_ok=True)
    (out / "heading_size.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()

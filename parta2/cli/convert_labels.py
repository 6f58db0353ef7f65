"""``parta2 convert-labels``: KITTI ``label_2`` (+ calib) <-> camera-free LiDAR-frame labels
(``parta2.data.convert_labels``)."""

from __future__ import annotations

from pathlib import Path

from parta2.data.convert_labels import convert_label_folder


def convert_labels_from_args(args) -> int:
    """``parta2 convert-labels`` (arguments: see ``parta2.cli.build_parser``)."""
    ids = None
    if args.split:
        from parta2.data.kitti.io import read_split

        ids = read_split(args.split)
    print(convert_label_folder(Path(args.labels), Path(args.calib), Path(args.out), args.to,
                               ids=ids))
    return 0

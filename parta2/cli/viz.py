"""``parta2 viz``: BEV pictures and HTML pages of a few frames (``parta2.viz``).

For each frame (``--frames`` or the first 4 of ``--split``) writes
``OUT/<frame>_bev.png`` and, with ``--html``, ``OUT/<frame>.html``.
Detections come from ``--checkpoint`` (a ``Detector`` built here, whose
``detect`` the viz calls; points coloured by the predicted part locations) or
``--det`` (KITTI result files; points in GT boxes coloured by their
ground-truth part locations); with neither, the ground truth alone is drawn.
``--score-threshold`` leaves out the detections scoring below it.
"""

from __future__ import annotations

from pathlib import Path

from parta2.viz.pictures import write_pictures
from parta2.viz.sources import check_sources, frame_ids, viz_frames


def viz_from_args(args) -> int:
    """``parta2 viz`` (arguments: see ``parta2.cli.build_parser``)."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ids = frame_ids(Path(args.data), args.split, args.frames)
    min_score = float(getattr(args, "score_threshold", 0.0))
    check_sources(bool(args.checkpoint), args.det, min_score)
    detect, view = None, None
    dims, inten = getattr(args, "point_dims", None), getattr(args, "intensity_max", None)
    if args.checkpoint:
        from parta2.engine.inference import Detector  # only when asked: --det needs no model

        detector = Detector.from_checkpoint(args.checkpoint)
        detect, view = detector.detect, detector.cfg.data.point_cloud_range
        data_cfg = detector.cfg.data
        dims = dims if dims is not None else getattr(data_cfg, "point_dims", None)
        inten = inten if inten is not None else getattr(data_cfg, "intensity_max", None)
    write_pictures(viz_frames(Path(args.data), args.split, ids, detect=detect, det_dir=args.det,
                              min_score=min_score, point_cloud_range=view, point_dims=dims,
                              intensity_max=inten), out, html=args.html)
    return 0

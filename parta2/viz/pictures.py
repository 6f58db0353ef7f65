"""A folder of pictures: each frame's BEV PNG and, if asked, its interactive HTML page.

What ``parta2 viz`` and the demo write: ``OUT/<frame>_bev.png`` (:func:`parta2.viz.bev.draw_bev`)
and ``OUT/<frame>.html`` (:func:`parta2.viz.html.write_html`) of the
:class:`~parta2.viz.sources.VizFrame` s they are given. The stage-I proposals go into
the HTML page only (a toggle, off at first), not into the PNG.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from parta2.viz.bev import draw_bev
from parta2.viz.html import write_html
from parta2.viz.sources import VizFrame

__all__ = ["write_pictures"]


def write_pictures(frames: Iterable[VizFrame], out: Path, html: bool = False) -> int:
    """Draw ``frames`` into ``out`` (created), printing one line per frame; returns the count."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    count = 0
    for vf in frames:
        png = draw_bev(vf.points, gt_boxes=vf.gt_boxes, pred_boxes=vf.pred_boxes,
                       scores=vf.pred_scores, labels=vf.pred_names, part_locs=vf.part_locs,
                       fg_scores=vf.fg_scores, point_cloud_range=vf.point_cloud_range,
                       title=vf.title,
                       out_path=out / f"{vf.frame_id}_bev.png")
        written = [png]
        if html:
            written.append(write_html(
                out / f"{vf.frame_id}.html", vf.points, gt_boxes=vf.gt_boxes,
                pred_boxes=vf.pred_boxes, scores=vf.pred_scores, labels=vf.pred_names,
                part_locs=vf.part_locs, fg_scores=vf.fg_scores, proposals=vf.proposals,
                title=vf.title))
        count += 1
        print(f"{vf.frame_id}: {len(vf.gt_boxes)} GT, "
              f"{0 if vf.pred_boxes is None else len(vf.pred_boxes)} predicted -> "
              + ", ".join(str(p) for p in written))
    print(f"{count} frame(s) drawn in {out}")
    return count

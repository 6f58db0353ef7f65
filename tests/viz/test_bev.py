"""parta2.viz.bev: the BEV PNG (size, point colours, boxes where they belong) and `parta2 viz`."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from viz_helpers import CAR, read_png, scene

from parta2.cli import main as cli_main
from parta2.cli.viz import viz_from_args
from parta2.errors import ConfigError
from parta2.structures import Detections
from parta2.viz.bev import DEFAULT_SIZE, bev_corners, draw_bev
from parta2.viz.sources import gt_part_locations

RANGE = (0.0, -20.0, -3.0, 45.0, 20.0, 1.0)
EMPTY_BOX = np.array([[35.0, -10.0, -1.0, 4.0, 2.0, 1.5, 0.0]])  # nothing else drawn there


def rgba(fig) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a Figure."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def pixel(fig, x: float, y: float) -> tuple[int, int]:
    """(row, col) of LiDAR (x, y) in the rendered image (the axes plot y horizontally)."""
    ax = fig.axes[0]
    px, py = ax.transData.transform((y, x))
    return int(round(fig.bbox.height - py)), int(round(px))


def near(img: np.ndarray, rc: tuple[int, int], r: int = 2) -> np.ndarray:
    return img[rc[0] - r: rc[0] + r + 1, rc[1] - r: rc[1] + r + 1].reshape(-1, 3).astype(int)


def is_green(px: np.ndarray) -> np.ndarray:
    return (px[:, 1] > 150) & (px[:, 0] < 80) & (px[:, 2] < 80)


def test_png_written_with_the_requested_size(tmp_path):
    pts, _ = scene()
    out = draw_bev(pts, gt_boxes=CAR, out_path=tmp_path / "a" / "bev.png", title="t")
    assert out == tmp_path / "a" / "bev.png" and out.is_file()
    assert read_png(out).shape == (DEFAULT_SIZE[1], DEFAULT_SIZE[0], 3)
    small = draw_bev(pts, out_path=tmp_path / "small.png", size=(400, 300))
    assert read_png(small).shape == (300, 400, 3)


def test_points_show_in_their_part_colours(tmp_path):
    pts, part = scene()
    part = np.where(np.isnan(part), np.nan, np.array([0.0, 0.0, 1.0]))  # every object point blue
    img = read_png(draw_bev(pts, part_locs=part, point_cloud_range=RANGE,
                            out_path=tmp_path / "p.png")).astype(int)
    blue = (img[..., 2] > 200) & (img[..., 0] < 60) & (img[..., 1] < 60)
    grey = (np.abs(img[..., 0] - img[..., 1]) < 8) & (np.abs(img[..., 1] - img[..., 2]) < 8) \
        & (img[..., 0] > 100) & (img[..., 0] < 230)
    assert blue.sum() > 50, "foreground points are not drawn in their part colour"
    assert grey.sum() > 500, "background points are not drawn grey"
    # no part locations at all: no blue, still points
    img2 = read_png(draw_bev(pts, point_cloud_range=RANGE, out_path=tmp_path / "q.png")).astype(int)
    assert ((img2[..., 2] > 200) & (img2[..., 0] < 60) & (img2[..., 1] < 60)).sum() == 0


def test_fg_scores_select_the_coloured_points():
    pts, part = scene()
    part = np.where(np.isnan(part), 0.5, np.array([0.0, 0.0, 1.0]))
    fg = np.zeros(len(pts))  # nothing is foreground -> no part colour
    img = rgba(draw_bev(pts, part_locs=part, fg_scores=fg, point_cloud_range=RANGE)).astype(int)
    assert ((img[..., 2] > 200) & (img[..., 0] < 60) & (img[..., 1] < 60)).sum() == 0


def test_a_box_changes_the_pixels_where_it_is_drawn():
    pts, _ = scene()
    without = draw_bev(pts, point_cloud_range=RANGE)
    with_box = draw_bev(pts, gt_boxes=EMPTY_BOX, point_cloud_range=RANGE)
    a, b = rgba(without), rgba(with_box)
    x, y = EMPTY_BOX[0, 0], EMPTY_BOX[0, 1]
    front = pixel(with_box, x + 2.0, y)  # middle of the front face
    side = pixel(with_box, x, y + 1.0)  # middle of the left side
    mark = pixel(with_box, x + 1.0, y)  # on the heading mark (centre -> front face)
    rear_inside = pixel(with_box, x - 1.0, y)  # inside the box, behind the centre: empty
    for rc in (front, side, mark):
        assert is_green(near(b, rc)).any(), f"no GT green at {rc}"
        assert not is_green(near(a, rc)).any()
    assert not is_green(near(b, rear_inside, 1)).any()
    changed = np.abs(a.astype(int) - b.astype(int)).sum(-1) > 0
    rows, cols = np.nonzero(changed)
    lo, hi = pixel(with_box, x - 2.0, y + 1.0), pixel(with_box, x + 2.0, y - 1.0)
    # every changed pixel lies around the box or in the legend (top-right corner)
    in_box = (rows >= lo[0] - 4) & (rows <= hi[0] + 4) & (cols >= lo[1] - 4) & (cols <= hi[1] + 4)
    in_legend = (rows < 0.3 * a.shape[0]) & (cols > 0.6 * a.shape[1])
    assert (in_box | in_legend).all()


def test_predicted_boxes_are_drawn_in_class_colours_with_scores():
    pts, _ = scene()
    fig = draw_bev(pts, pred_boxes=torch.tensor(EMPTY_BOX, dtype=torch.float32),
                   scores=torch.tensor([0.76]), labels=torch.tensor([1]), names=["Car"],
                   point_cloud_range=RANGE)
    img = rgba(fig).astype(int)
    front = near(img, pixel(fig, EMPTY_BOX[0, 0] + 2.0, EMPTY_BOX[0, 1]))
    assert ((front[:, 0] > 180) & (front[:, 1] < 80) & (front[:, 2] < 80)).any()  # Car red
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert texts == ["Car 0.76"]
    # below min_score: not drawn
    fig2 = draw_bev(pts, pred_boxes=EMPTY_BOX, scores=[0.2], labels=["Car"], min_score=0.5,
                    point_cloud_range=RANGE)
    assert len(fig2.axes[0].texts) == 0 and len(fig2.axes[0].collections) == 1  # points only


def test_torch_and_numpy_inputs_draw_the_same_picture():
    pts, part = scene()
    part = np.nan_to_num(part, nan=0.5)
    a = rgba(draw_bev(pts, gt_boxes=CAR, part_locs=part, point_cloud_range=RANGE))
    b = rgba(draw_bev(torch.from_numpy(pts), gt_boxes=torch.from_numpy(CAR).float(),
                      part_locs=torch.from_numpy(part).float(), point_cloud_range=RANGE))
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_empty_inputs_and_default_range():
    fig = draw_bev(np.zeros((0, 4)), gt_boxes=np.zeros((0, 7)))
    assert rgba(fig).shape == (DEFAULT_SIZE[1], DEFAULT_SIZE[0], 3)
    pts, _ = scene()
    ax = draw_bev(pts[:, :3]).axes[0]
    assert ax.get_xlim()[0] > ax.get_xlim()[1]  # +y to the left
    assert ax.get_ylim()[1] >= pts[:, 0].max()


@pytest.mark.parametrize("kwargs", [
    {"points": np.zeros((5, 2))},
    {"points": np.zeros((5, 4)), "gt_boxes": np.zeros((2, 6))},
    {"points": np.zeros((5, 4)), "part_locs": np.zeros((4, 3))},
    {"points": np.zeros((5, 4)), "pred_boxes": np.zeros((2, 7)), "scores": [0.5]},
    {"points": np.zeros((5, 4)), "pred_boxes": np.zeros((2, 7)), "labels": [1]},
])
def test_bad_shapes_raise_value_error(kwargs):
    with pytest.raises(ValueError, match="draw_bev"):
        draw_bev(**kwargs)


def test_bev_corners_front_mark_is_on_the_heading():
    outline, front = bev_corners(np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2]]))
    assert outline.shape == (1, 4, 2)
    np.testing.assert_allclose(front[0], [1.0, 4.0], atol=1e-9)  # 2 m along +y


def test_gt_part_locations_inside_boxes_only():
    pts, part = scene()
    got, inside = gt_part_locations(pts, CAR)
    obj = ~np.isnan(part[:, 0])
    assert inside[obj].all() and not np.isnan(got[obj]).any()
    np.testing.assert_allclose(got[obj], part[obj], atol=1e-4)
    assert np.isnan(got[inside == 0]).all()


# --------------------------------------------------------------------------- the command


class _Args:
    def __init__(self, **kw):
        self.checkpoint = None
        self.det = None
        self.split = "val"
        self.frames = None
        self.html = False
        self.__dict__.update(kw)


def test_viz_det_folder_writes_png_and_html(tiny_root, tmp_path, capsys):
    out = tmp_path / "viz"
    rc = viz_from_args(_Args(data=str(tiny_root), det=str(tiny_root / "results"), out=str(out),
                             html=True))
    assert rc == 0
    for fid in ("000000", "000001"):
        assert read_png(out / f"{fid}_bev.png").shape == (DEFAULT_SIZE[1], DEFAULT_SIZE[0], 3)
        assert (out / f"{fid}.html").stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "000000: 1 GT, 1 predicted" in text and "drawn without detections" in text
    # the prediction's score shows in the HTML data
    assert '"scores":[0.87]' in (out / "000000.html").read_text()


def test_viz_score_threshold_leaves_out_lower_scores(tiny_root, tmp_path, capsys):
    from parta2.viz.sources import viz_frames

    det = str(tiny_root / "results")
    kept, = viz_frames(tiny_root, "val", ["000000"], det_dir=det, min_score=0.87)
    dropped, = viz_frames(tiny_root, "val", ["000000"], det_dir=det, min_score=0.9)
    assert len(kept.pred_boxes) == 1 and kept.pred_names == ["Car"]
    assert len(dropped.pred_boxes) == len(dropped.pred_scores) == len(dropped.pred_names) == 0
    assert "0 detections (score >= 0.9)" in dropped.title
    out = tmp_path / "thr"
    assert cli_main(["viz", "--data", str(tiny_root), "--det", det, "--frames", "000000",
                     "--out", str(out), "--html", "--score-threshold", "0.9"]) == 0
    assert '"scores":[]' in (out / "000000.html").read_text()
    for bad in (-0.1, float("nan")):
        with pytest.raises(ConfigError, match="score-threshold"):
            next(viz_frames(tiny_root, "val", ["000000"], det_dir=det, min_score=bad))


def test_viz_cli_frames_and_errors(tiny_root, tmp_path):
    out = tmp_path / "cli"
    assert cli_main(["viz", "--data", str(tiny_root), "--frames", "000001", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["000001_bev.png"]
    assert cli_main(["viz", "--data", str(tiny_root), "--frames", "000009", "--out", str(out)]) == 1
    both = _Args(data=str(tiny_root), det=str(tiny_root), checkpoint="x.pt", out=str(out))
    with pytest.raises(ConfigError, match="not both"):
        viz_from_args(both)


class _FakeDetector:
    """Stands in for parta2.engine.inference.Detector: detects the GT car, part-coloured points."""

    class cfg:  # noqa: N801 - mimics Detector.cfg.data.point_cloud_range
        class data:  # noqa: N801
            point_cloud_range = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)

    calls: list = []

    @classmethod
    def from_checkpoint(cls, path, device=None):
        cls.calls.append(path)
        return cls()

    def detect(self, points, calib=None, image_size=None, frame_id=""):
        pts = torch.as_tensor(points)[:, :3].float()
        part = torch.full((len(pts), 3), 0.5)
        seg = torch.zeros(len(pts))
        seg[-400:] = 0.9  # the scene's object points come last
        part[-400:] = torch.tensor([1.0, 0.0, 1.0])
        return Detections(boxes=torch.tensor(CAR, dtype=torch.float32), scores=torch.tensor([0.9]),
                          labels=torch.tensor([1]), names=["Car"], frame_id=frame_id,
                          point_coords=pts, point_seg_scores=seg, point_part_locs=part)


def test_viz_checkpoint_uses_the_detector(tiny_root, tmp_path, monkeypatch):
    import parta2.engine.inference as inference

    monkeypatch.setattr(inference, "Detector", _FakeDetector)
    out = tmp_path / "ckpt"
    rc = viz_from_args(_Args(data=str(tiny_root), checkpoint="model.pt", out=str(out), html=True,
                             frames="000000"))
    assert rc == 0 and _FakeDetector.calls == ["model.pt"]
    img = read_png(out / "000000_bev.png").astype(int)
    magenta = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] > 200)
    assert magenta.sum() > 20, "predicted part colours missing from the picture"
    assert (out / "000000.html").is_file()

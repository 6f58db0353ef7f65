"""parta2.viz.html: a self-contained page that embeds the frame and renders it offline.

The Chromium tests load the page in headless Chromium (Debian ``chromium``) from
a ``file://`` URL and check its screenshot; they skip when Chromium is not
installed. The page draws with WebGL when the browser gives it a context and
with its 2D-canvas fallback otherwise: the default page is tested with
whichever renderer it picked (reported in ``data-renderer``), and the
fallback is tested on its own with ``?renderer=2d``. ``?panel=0`` hides the
control panel; its region is left out of the pixel counts all the same, so
that its colour swatches never pass for drawn points (say, when the script
fails before it hides the panel).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from viz_helpers import CAR, chromium, read_png, run_chromium, scene

from parta2.viz.html import MAX_POINTS, page_data, write_html

PART = np.array([1.0, 0.0, 1.0])  # every object point magenta in the page
needs_chromium = pytest.mark.skipif(
    chromium() is None,
    reason="headless Chromium not installed (Debian: apt-get install -y chromium); "
           "the HTML viewer's screenshot test did not run",
)


def embedded(text: str) -> dict:
    m = re.search(r'<script type="application/json" id="parta2-data">(.*?)</script>', text, re.S)
    assert m, "no embedded data"
    return json.loads(m.group(1))


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """A page of the test scene: object points magenta, one GT and one predicted box."""
    pts, part = scene()
    part = np.where(np.isnan(part), np.nan, PART)
    pred = CAR + np.array([0.5, 0.3, 0, 0, 0, 0, 0.1])
    path = tmp_path_factory.mktemp("html") / "frame.html"
    write_html(path, pts, gt_boxes=CAR, pred_boxes=pred, scores=[0.8], labels=["Car"],
               part_locs=part, title="test </script> frame")
    return path, pts


def test_page_is_self_contained(page):
    text = page[0].read_text()
    assert "http://" not in text and "https://" not in text
    assert not re.search(r"\bsrc\s*=", text), "the page references an external resource"
    assert not re.search(r"@import|url\(|<link\b|//cdn", text)
    assert text.count("<script") == 2 and "</html>" in text.strip()[-10:]


def test_page_embeds_the_frame(page):
    path, pts = page
    data = embedded(path.read_text())
    assert data["n"] == len(pts)
    xyz = np.array(data["xyz"]).reshape(-1, 3) / 100
    np.testing.assert_allclose(xyz, pts[:, :3], atol=0.0051)  # rounded to centimetres
    part = np.array(data["part"]).reshape(-1, 3)
    assert (part[-400:] == [255, 0, 255]).all()  # the object points (last in the scene)
    grey = part[:-400]
    assert (grey[:, 0] == grey[:, 1]).all() and (grey[:, 1] == grey[:, 2]).all()
    assert np.array(data["gt"]["corners"]).shape == (1, 8, 3)
    assert data["pred"]["scores"] == [0.8] and data["pred"]["labels"] == ["Car"]
    assert data["title"] == "test </script> frame"  # escaped in the page, intact in the data
    assert "test </script> frame" not in path.read_text()


def test_points_are_subsampled_foreground_first(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (MAX_POINTS + 5000, 4))
    part = np.full((len(pts), 3), np.nan)
    part[:100] = 0.25
    data = page_data(torch.from_numpy(pts), part_locs=part, max_points=MAX_POINTS)
    assert data["n"] == MAX_POINTS
    col = np.array(data["part"]).reshape(-1, 3)
    assert (col == 64).all(axis=1).sum() == 100  # every foreground point kept
    small = page_data(pts[:10])
    assert small["n"] == 10 and small["part"] is None


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="write_html"):
        page_data(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="write_html"):
        page_data(np.zeros((4, 3)), gt_boxes=np.zeros((1, 5)))


# --------------------------------------------------------------------------- in Chromium


PANEL = (slice(0, 240), slice(0, 400))  # rows, columns of the control panel (and a margin)


def _colour_counts(img: np.ndarray) -> dict[str, int]:
    px = img.astype(int)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    outside = np.ones(img.shape[:2], dtype=bool)
    outside[PANEL] = False
    return {
        "magenta": int(((r > 200) & (g < 70) & (b > 200) & outside).sum()),
        "green": int(((g > 150) & (r < 80) & (b < 80) & outside).sum()),
        "grey": int(((abs(r - g) < 10) & (abs(g - b) < 10) & (r > 100) & outside).sum()),
    }


def _check_screenshot(path, what: str) -> None:
    img = read_png(path)
    assert img.shape == (600, 800, 3)
    counts = _colour_counts(img)
    assert counts["magenta"] > 30, f"{what}: part-coloured points not rendered ({counts})"
    assert counts["grey"] > 300, f"{what}: background points not rendered ({counts})"
    assert counts["green"] > 10, f"{what}: GT box not rendered ({counts})"


@needs_chromium
def test_chromium_renders_the_page(page, tmp_path):
    url = page[0].resolve().as_uri() + "?panel=0"
    dom = run_chromium(url, tmp_path)
    body = re.search(r"<body[^>]*>", dom).group(0)
    assert "data-error" not in body, f"script error: {body}"
    renderer = re.search(r'data-renderer="(\w+)"', body).group(1)
    assert renderer in ("webgl", "2d")
    assert int(re.search(r'data-points="(\d+)"', body).group(1)) > 0
    shot = tmp_path / "auto.png"
    run_chromium(url, tmp_path, screenshot=shot)
    _check_screenshot(shot, f"default page (renderer {renderer})")


@needs_chromium
def test_chromium_renders_the_2d_fallback(page, tmp_path):
    shot = tmp_path / "2d.png"
    run_chromium(page[0].resolve().as_uri() + "?panel=0&renderer=2d", tmp_path, screenshot=shot)
    _check_screenshot(shot, "2D-canvas fallback")

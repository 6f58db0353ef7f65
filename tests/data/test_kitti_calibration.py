"""parta2.data.kitti.calibration: reading/writing calib files and the projections."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from parta2.data.kitti import Calibration, read_calib, write_calib
from parta2.errors import DataFormatError

# A KITTI calib file as the dataset ships them (all seven keys, %.12e values)
KITTI_000000 = """\
P0: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 0.000000000000e+00 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 -3.797842000000e+02 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 4.575831000000e+01 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 -3.454157000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.981016000000e-03
P3: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 -3.341081000000e+02 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 2.330660000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.201153000000e-03
R0_rect: 9.999128000000e-01 1.009263000000e-02 -8.511932000000e-03 -1.012729000000e-02 9.999406000000e-01 -4.037671000000e-03 8.470675000000e-03 4.123522000000e-03 9.999556000000e-01
Tr_velo_to_cam: 6.927964000000e-03 -9.999722000000e-01 -2.757829000000e-03 -2.457729000000e-02 -1.162982000000e-03 2.749836000000e-03 -9.999955000000e-01 -6.127237000000e-02 9.999753000000e-01 6.931141000000e-03 -1.143899000000e-03 -3.321029000000e-01
Tr_imu_to_velo: 9.999976000000e-01 7.553071000000e-04 -2.035826000000e-03 -8.086759000000e-01 -7.854027000000e-04 9.998898000000e-01 -1.482298000000e-02 3.195559000000e-01 2.024406000000e-03 1.482454000000e-02 9.998881000000e-01 -7.997231000000e-01

"""


@pytest.fixture
def calib(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_text(KITTI_000000)
    return read_calib(path)


def test_read_calib_matrices(calib):
    assert calib.P2.shape == (3, 4) and calib.R0_rect.shape == (3, 3)
    assert calib.P2[0, 3] == 45.75831 and calib.Tr_velo_to_cam[2, 3] == -0.3321029
    assert calib.Tr_imu_to_velo is not None and calib.Tr_imu_to_velo[0, 3] == -0.8086759


def test_calib_round_trip_is_exact(calib, tmp_path):
    write_calib(tmp_path / "out" / "c.txt", calib)
    assert read_calib(tmp_path / "out" / "c.txt") == calib
    typical = Calibration.typical()
    write_calib(tmp_path / "t.txt", typical)
    back = read_calib(tmp_path / "t.txt")
    assert back == typical and back.Tr_imu_to_velo is None


def test_projection_chain_matches_the_readme_formula(calib):
    """x = P2 · R0_rect · Tr_velo_to_cam · X with R0 and Tr padded to 4 x 4."""
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(5, 60, 20), rng.uniform(-20, 20, 20), rng.uniform(-2, 1, 20)], 1)
    r0, tr = np.eye(4), np.eye(4)
    r0[:3, :3] = calib.R0_rect
    tr[:3] = calib.Tr_velo_to_cam
    hom = (calib.P2 @ r0 @ tr @ np.c_[pts, np.ones(20)].T).T
    uv, depth = calib.lidar_to_image(pts)
    np.testing.assert_allclose(uv, hom[:, :2] / hom[:, 2:], rtol=1e-12)
    rect = calib.lidar_to_rect(pts)
    np.testing.assert_allclose(depth, rect[:, 2], atol=1e-12)
    np.testing.assert_allclose(calib.rect_to_lidar(rect), pts, atol=1e-10)


def test_projections_keep_the_kind_of_input(calib):
    pts = torch.tensor([[10.0, 1.0, -1.0], [20.0, -2.0, 0.5]], dtype=torch.float32)
    rect = calib.lidar_to_rect(pts)
    assert isinstance(rect, torch.Tensor) and rect.dtype == torch.float32
    np.testing.assert_allclose(rect.numpy(), calib.lidar_to_rect(pts.numpy().astype(np.float64)),
                               atol=1e-5)
    back = calib.rect_to_lidar(rect.double())
    assert back.dtype == torch.float64
    torch.testing.assert_close(back.float(), pts, atol=1e-5, rtol=0)
    uv, depth = calib.rect_to_image(rect)
    assert isinstance(uv, torch.Tensor) and uv.shape == (2, 2) and depth.shape == (2,)
    assert calib.lidar_to_rect(pts.numpy()).dtype == np.float32
    assert calib.lidar_to_rect(np.zeros((0, 3))).shape == (0, 3)
    batched = calib.lidar_to_rect(np.zeros((2, 5, 3)))
    assert batched.shape == (2, 5, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        calib.lidar_to_rect(np.zeros((4, 2)))


def test_typical_calibration_axes():
    calib = Calibration.typical(velo_to_cam=(0.0, 0.0, 0.0))
    # LiDAR forward/left/up -> camera z / -x / -y
    np.testing.assert_allclose(calib.lidar_to_rect(np.array([[10.0, 2.0, 1.0]])), [[-2.0, -1.0, 10.0]])
    uv, _ = calib.rect_to_image(np.array([[0.0, 0.0, 10.0]]))
    np.testing.assert_allclose(uv, [[609.5593 + 721.5377 * 0.06 / 10, 172.854]])


def test_boxes_to_image_clips(calib):
    corners = np.array([[[x, y, z] for x in (-1, 1) for y in (0, 1.5) for z in (10, 12)]], float)
    box = calib.boxes_to_image(corners)
    assert box.shape == (1, 4) and box[0, 0] < box[0, 2] and box[0, 1] < box[0, 3]
    wide = corners.copy()
    wide[..., 0] *= 100
    clipped = calib.boxes_to_image(wide, image_size=(375, 1242))
    np.testing.assert_allclose(clipped[0, [0, 2]], [0, 1241])
    t = calib.boxes_to_image(torch.from_numpy(wide), image_size=(375, 1242))
    np.testing.assert_allclose(t.numpy(), clipped)


def test_missing_calibration_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="calibration file not found"):
        read_calib(tmp_path / "nope.txt")


def test_missing_keys_and_bad_values(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text("\n".join(line for line in KITTI_000000.splitlines()
                              if not line.startswith(("P3", "R0_rect"))))
    with pytest.raises(DataFormatError, match="c.txt: missing calibration keys: P3, R0_rect"):
        read_calib(path)
    path.write_text(KITTI_000000.replace("R0_rect: 9.999128000000e-01 ", "R0_rect: "))
    with pytest.raises(DataFormatError, match="c.txt:5: R0_rect needs 9 values, got 8"):
        read_calib(path)
    path.write_text(KITTI_000000.replace("4.575831000000e+01", "abc"))
    with pytest.raises(DataFormatError, match="c.txt:3: P2 has a value that is not a number"):
        read_calib(path)
    path.write_text(KITTI_000000 + "garbage line\n")
    with pytest.raises(DataFormatError, match="c.txt:9: expected 'KEY: values'"):
        read_calib(path)


def test_aliases_and_unknown_keys(tmp_path):
    text = KITTI_000000.replace("R0_rect:", "R_rect:").replace("Tr_velo_to_cam:", "Tr_velo_cam:")
    (tmp_path / "c.txt").write_text(text + "Extra: 1 2 3\n")
    calib = read_calib(tmp_path / "c.txt")
    assert calib.R0_rect[0, 0] == 0.9999128


def test_calibration_checks_shapes():
    c = Calibration.typical()
    with pytest.raises(ValueError, match="P2 must be"):
        Calibration(P0=c.P0, P1=c.P1, P2=np.eye(3), P3=c.P3, R0_rect=c.R0_rect,
                    Tr_velo_to_cam=c.Tr_velo_to_cam)

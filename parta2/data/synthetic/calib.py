"""The KITTI calibration every simulated frame uses: the 2011_09_26 drive's.

Values as published in KITTI raw's ``2011_09_26/calib_cam_to_cam.txt``
(``P_rect_00..03``, ``R_rect_00``), ``calib_velo_to_cam.txt`` (R, T) and
``calib_imu_to_velo.txt``; the object benchmark's calib files of frames from
that day hold the same numbers (P2 = [721.5377 0 609.5593 44.85728; 0 721.5377
172.854 0.2163791; 0 0 1 0.002745884]). Image size 1242 x 375.
"""

from __future__ import annotations

import numpy as np

from parta2.data.kitti import Calibration

IMAGE_SIZE = (375, 1242)  # (height, width) of image_2

_P0 = [7.215377e02, 0.0, 6.095593e02, 0.0, 0.0, 7.215377e02, 1.728540e02, 0.0, 0.0, 0.0, 1.0, 0.0]
_P1 = [7.215377e02, 0.0, 6.095593e02, -3.875744e02, 0.0, 7.215377e02, 1.728540e02, 0.0,
       0.0, 0.0, 1.0, 0.0]
_P2 = [7.215377e02, 0.0, 6.095593e02, 4.485728e01, 0.0, 7.215377e02, 1.728540e02, 2.163791e-01,
       0.0, 0.0, 1.0, 2.745884e-03]
_P3 = [7.215377e02, 0.0, 6.095593e02, -3.395242e02, 0.0, 7.215377e02, 1.728540e02, 2.199936e00,
       0.0, 0.0, 1.0, 2.729905e-03]
_R0 = [9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
       7.402527e-03, 4.351614e-03, 9.999631e-01]
_VELO_R = [7.533745e-03, -9.999714e-01, -6.166020e-04, 1.480249e-02, 7.280733e-04, -9.998902e-01,
           9.998621e-01, 7.523790e-03, 1.480755e-02]
_VELO_T = [-4.069766e-03, -7.631618e-02, -2.717806e-01]
_IMU_R = [9.999976e-01, 7.553071e-04, -2.035826e-03, -7.854027e-04, 9.998898e-01, -1.482298e-02,
          2.024406e-03, 1.482454e-02, 9.998881e-01]
_IMU_T = [-8.086759e-01, 3.195559e-01, -7.997231e-01]


def _rt(r, t) -> np.ndarray:
    return np.hstack([np.reshape(r, (3, 3)), np.reshape(t, (3, 1))])


def kitti_calibration() -> Calibration:
    """A fresh ``Calibration`` with the 2011_09_26 matrices."""
    return Calibration(
        P0=np.reshape(_P0, (3, 4)), P1=np.reshape(_P1, (3, 4)), P2=np.reshape(_P2, (3, 4)),
        P3=np.reshape(_P3, (3, 4)), R0_rect=np.reshape(_R0, (3, 3)),
        Tr_velo_to_cam=_rt(_VELO_R, _VELO_T), Tr_imu_to_velo=_rt(_IMU_R, _IMU_T),
    )

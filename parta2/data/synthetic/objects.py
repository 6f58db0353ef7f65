"""Objects of the simulated world, built from primitives.

A ``Template`` is an object in its own frame: origin on the ground below its
centre, x along its heading (forward), y to its left, z up. Target classes
(Car, Van, Truck, Pedestrian, Cyclist) take their *label* dimensions
(l along x, w along y, h) from ``SIZE_STATS`` and fill them with
primitives shaped like the class; the label box is the tight axis-aligned box
around the primitives, enlarged by ``LABEL_MARGIN`` on the sides and the top and by
``LABEL_MARGIN_BOTTOM`` below (the box's bottom stays about at the ground), so
the sensor's range noise (sigma 2 cm, truncated at 2 sigma) keeps the object's
points inside its box: 4 cm along a ray moves a point at most 4 cm off a side
face, and at most 4 cm x sin(24.9 deg) = 1.7 cm below the bottom on the
steepest beam. (A KITTI annotator's box is not tighter than the point spread
either.)

Sizes (m), ``SIZE_STATS``: each of l, w, h is a normal (mean, std) truncated to
[lo, hi] (resampled, not clipped, so no mass piles up at the bounds), drawn
independently of the body type the builder then picks. Sources:

- Car: KITTI training-set car labels, l 3.88 +- 0.43, w 1.63 +- 0.10,
  h 1.52 +- 0.13 (mean +- std; Wang et al., "Train in Germany, Test in the USA:
  Making 3D Object Detectors Generalize", CVPR 2020, arXiv 2005.08139, the
  dataset-statistics table; their code computes them as the mean and std of
  every Car label of the split, github.com/cxy1997/3D_adapt_auto_driving
  ``stat_norm/stat.py``). The means agree with the KITTI Car anchor that
  SECOND, Part-A^2 (§3.1.3) and OpenPCDet (``tools/cfgs/kitti_models/PartA2.yaml``)
  use, 3.9 x 1.6 x 1.56. Bounds: mean +- 2.5 std.
- Pedestrian and Cyclist: the means are the KITTI anchors of the same
  sources (Pedestrian 0.8 x 0.6 x 1.73, Cyclist 1.76 x 0.6 x 1.73). No
  published spread was found; the std are our choice: 0.10 m on the height
  (adult stature spread plus posture), 0.15 / 0.10 m on the length / width
  (stride and arm swing change a walker's footprint more than a body's width),
  bounds where the shapes still fit.
- Van and Truck: no published KITTI statistics were found; means and spreads
  are our choice from common vehicle dimensions (a panel van ~5 m x 1.9 m x 2.2 m,
  a rigid truck 6.5-13 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .primitives import BOX, CYL_Y, CYL_Z, ELLIPSOID

LABEL_MARGIN = 0.05  # m added to each side and the top of the tight box (> 2 x range noise)
LABEL_MARGIN_BOTTOM = 0.02  # m below the tight box (steepest beam's share of the noise)
TARGET_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")

# (mean, std, lo, hi) for l, w, h: a normal truncated to [lo, hi] (see the module docstring).
SIZE_STATS = {
    "Car": ((3.88, 0.43, 2.81, 4.96), (1.63, 0.10, 1.38, 1.88), (1.52, 0.13, 1.20, 1.85)),
    "Pedestrian": ((0.80, 0.15, 0.45, 1.15), (0.60, 0.10, 0.40, 0.85), (1.73, 0.10, 1.45, 2.00)),
    "Cyclist": ((1.76, 0.15, 1.40, 2.10), (0.60, 0.10, 0.42, 0.85), (1.73, 0.10, 1.50, 2.00)),
    "Van": ((5.08, 0.46, 4.30, 6.00), (1.90, 0.10, 1.75, 2.15), (2.21, 0.17, 1.90, 2.60)),
    "Truck": ((10.1, 2.6, 6.5, 13.0), (2.58, 0.16, 2.30, 2.80), (3.25, 0.42, 2.70, 3.90)),
}
SIZE_DRAWS = 16  # normal draws per dimension; the first inside [lo, hi] is used (fixed count:
# the generator advances the same way whatever the outcome; all 16 outside has p < 1e-5)
CAR_BODIES = ("sedan", "hatchback", "estate", "suv", "mpv")
CAR_BODY_WEIGHTS = (0.35, 0.25, 0.15, 0.15, 0.10)  # our choice: a German street's mix


@dataclass(eq=False)
class Template:
    """An object in its own frame.

    ``kind`` (k,), ``center`` (k,3), ``half`` (k,3), ``reflectivity`` (k,),
    ``dropout`` (k,): its k primitives (see ``primitives``; all aligned with
    the object's axes). ``box_center`` (3,) and ``box_size`` (3,) (l, w, h):
    the label box in the object frame; ``name`` the class or clutter type;
    ``variant`` the body type of a car (``CAR_BODIES``), else "".
    """

    name: str
    kind: np.ndarray
    center: np.ndarray
    half: np.ndarray
    reflectivity: np.ndarray
    dropout: np.ndarray
    box_center: np.ndarray
    box_size: np.ndarray
    variant: str = ""

    @property
    def target(self) -> bool:
        return self.name in TARGET_CLASSES

    def footprints(self) -> tuple[np.ndarray, np.ndarray]:
        """Collision shapes in the object frame: ``(rects (F,4) [x, y, dx, dy], z (F,2))``.

        A target is its label box; clutter is the bounding box of each primitive,
        so one may walk under a tree's crown but not through its trunk.
        """
        if self.target:
            c, s = self.box_center, self.box_size
            return (np.array([[c[0], c[1], s[0], s[1]]]),
                    np.array([[c[2] - s[2] / 2, c[2] + s[2] / 2]]))
        rects = np.concatenate([self.center[:, :2], 2 * self.half[:, :2]], axis=1)
        z = np.stack([self.center[:, 2] - self.half[:, 2], self.center[:, 2] + self.half[:, 2]], 1)
        return rects, z


class _Builder:
    def __init__(self, name: str):
        self.name = name
        self.rows: list[tuple[int, tuple, tuple, float, float]] = []

    def box(self, lo, hi, refl, drop=0.0):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.rows.append((BOX, tuple((lo + hi) / 2), tuple((hi - lo) / 2), refl, drop))

    def add(self, kind, center, half, refl, drop=0.0):
        self.rows.append((kind, tuple(center), tuple(half), refl, drop))

    def build(self, margin: float) -> Template:
        kind = np.array([r[0] for r in self.rows], np.int8)
        center = np.array([r[1] for r in self.rows], float)
        half = np.array([r[2] for r in self.rows], float)
        lo = (center - half).min(axis=0)
        hi = (center + half).max(axis=0)
        lo = lo - np.array([margin, margin, min(margin, LABEL_MARGIN_BOTTOM)])
        hi = hi + margin
        return Template(self.name, kind, center, half,
                        np.array([r[3] for r in self.rows]), np.array([r[4] for r in self.rows]),
                        (lo + hi) / 2, hi - lo)


def sample_size(name: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """Label dimensions (l, w, h) of a class: each a truncated normal (``SIZE_STATS``)."""
    out = []
    for m, s, lo, hi in SIZE_STATS[name]:
        draws = rng.normal(m, s, SIZE_DRAWS)
        inside = (draws >= lo) & (draws <= hi)
        out.append(float(draws[np.argmax(inside)]) if inside.any() else float(m))
    return tuple(out)


def _paint(rng):
    # Car paint: many dark and grey cars, some white/silver (bright) ones.
    return float(rng.choice([0.08, 0.15, 0.25, 0.4, 0.6], p=[0.2, 0.25, 0.25, 0.15, 0.15]))


GLASS_REFLECTIVITY, GLASS_DROPOUT = 0.08, 0.55  # windows: dark and mostly no return
# Retro-reflectors: number plates (front and rear) and the red reflex reflectors of the rear
# lamps return the laser almost straight back, so they are the brightest parts of a vehicle.
RETRO_REFLECTIVITY = 0.9  # as the retro-reflective sign plates
PLATE = (0.52, 0.11)  # m, width x height: the EU plate (Council Regulation (EC) No 2411/98)
LAMP_DEPTH = 0.04  # m: reflectors stand this far proud of the body face they sit on
FACE_SETBACK = 0.01  # m: the body face behind a reflector is set back by this much


def _retro_reflectors(b: _Builder, L: float, W: float, plate_z: tuple[float, float],
                      lamp_z: tuple[float, float] | None, lamp_w: float, front: bool) -> None:
    """A number plate on the front (``front``) or rear face (x = +-L/2), and on the rear two
    lamp reflectors at its outer corners (``lamp_z`` bottom/top, ``lamp_w`` wide).

    Rear reflex reflectors are mandatory at the rear only (UNECE Regulation No. 48, rear
    retro-reflectors, non-triangular), so the rear carries three bright patches and the front
    one: a front/back cue in the intensity, as on real scans."""
    x0, x1 = (L / 2 - LAMP_DEPTH, L / 2) if front else (-L / 2, -L / 2 + LAMP_DEPTH)
    pw = min(PLATE[0], 0.45 * W) / 2
    b.box((x0, -pw, plate_z[0]), (x1, pw, plate_z[1]), RETRO_REFLECTIVITY)
    if lamp_z is not None:
        for sy in (1, -1):
            y_out, y_in = sy * (W / 2 - 0.03), sy * (W / 2 - 0.03 - lamp_w)
            b.box((x0, min(y_out, y_in), lamp_z[0]), (x1, max(y_out, y_in), lamp_z[1]),
                  RETRO_REFLECTIVITY)


def car(rng: np.random.Generator, size=None, name: str = "Car", body: str | None = None) -> Template:
    """A car of one body type (``CAR_BODIES``): body, bonnet, windscreen, glass cabin, roof,
    four wheels.

    The size comes first (``sample_size``), the body type independently after it
    (``CAR_BODY_WEIGHTS``, or ``body``), so a body type does not tell the size.
    Body types differ in where the cabin ends (sedan: a boot behind it; hatchback:
    near the rear, with a sloped hatch; estate, SUV, MPV: at the rear), in the belt
    line and ground clearance (SUV high, MPV low belt, short bonnet) and the wheel size.
    Like a real car the shape is clearly not symmetric front to back: the bonnet in
    front is lower than the rear (boot or cabin), the cabin sits behind the middle and
    the windscreen steps up from the bonnet; and in the intensity, the rear shows a number
    plate and two lamp reflectors, the front a plate alone (``_retro_reflectors``). A
    front/back-symmetric car would make the heading, and with it the part locations x and
    y, unobservable from the points.
    """
    l, w, h = size or sample_size(name, rng)
    if body is None:
        body = CAR_BODIES[int(rng.choice(len(CAR_BODIES), p=CAR_BODY_WEIGHTS))]
    L, W, H = l - 2 * LABEL_MARGIN, w - 2 * LABEL_MARGIN, h - LABEL_MARGIN - LABEL_MARGIN_BOTTOM
    b = _Builder(name)
    paint = _paint(rng)
    rw_range = {"suv": (0.33, 0.38), "mpv": (0.30, 0.34)}.get(body, (0.29, 0.33))
    rw = float(min(rng.uniform(*rw_range), 0.24 * H))
    overhang = rw + L * float(rng.uniform(0.14, 0.2))
    belt_range = {"suv": (0.58, 0.65), "mpv": (0.45, 0.52)}.get(body, (0.52, 0.6))
    belt = H * float(rng.uniform(*belt_range))
    floor = (0.9 if body == "suv" else 0.55) * rw  # body bottom (ground clearance)
    for sx in (1, -1):
        for sy in (1, -1):
            b.add(CYL_Y, (sx * (L / 2 - overhang), sy * (W / 2 - 0.11), rw), (rw, 0.1, rw), 0.05)
    hood_range = {"sedan": (0.24, 0.3), "mpv": (0.12, 0.18)}.get(body, (0.22, 0.27))
    cab_front = L / 2 - L * float(rng.uniform(*hood_range))
    if body == "sedan":
        cab_rear = cab_front - L * float(rng.uniform(0.4, 0.5))
    elif body == "hatchback":
        cab_rear = -L / 2 + float(rng.uniform(0.1, 0.25))
    else:
        cab_rear = -L / 2 + float(rng.uniform(0.04, 0.12))
    screen = float(rng.uniform(0.25, 0.4))  # windscreen step, in front of the cabin
    hood_drop = H * float(rng.uniform(0.06, 0.12))
    b.box((-L / 2 + FACE_SETBACK, -W / 2, floor), (cab_front, W / 2, belt), paint)  # rear body
    b.box((cab_front, -W / 2, floor), (L / 2 - FACE_SETBACK, W / 2, belt - hood_drop),
          paint)  # bonnet
    _retro_reflectors(b, L, W, (floor + 0.05, floor + 0.05 + PLATE[1]), None, 0.0, front=True)
    _retro_reflectors(b, L, W, (floor + 0.2, floor + 0.2 + PLATE[1]),
                      (belt - 0.2, belt - 0.06), 0.18 * W, front=False)
    inset = float(rng.uniform(0.04, 0.08) if body in ("suv", "mpv") else rng.uniform(0.06, 0.12))
    roof = 0.05
    hatch = L * float(rng.uniform(0.06, 0.1)) if body == "hatchback" else 0.0
    b.box((cab_rear + hatch, -W / 2 + inset, belt), (cab_front, W / 2 - inset, H - roof),
          GLASS_REFLECTIVITY, drop=GLASS_DROPOUT)
    if hatch:  # the sloped hatch as a lower glass step at the rear of the cabin
        b.box((cab_rear, -W / 2 + inset, belt), (cab_rear + hatch, W / 2 - inset,
              belt + 0.6 * (H - belt)), GLASS_REFLECTIVITY, drop=GLASS_DROPOUT)
    b.box((cab_front, -W / 2 + inset, belt - hood_drop),
          (cab_front + screen, W / 2 - inset, belt + 0.4 * (H - belt)), GLASS_REFLECTIVITY,
          drop=GLASS_DROPOUT)
    b.box((cab_rear + hatch + 0.1, -W / 2 + inset + 0.05, H - roof),
          (cab_front - 0.1, W / 2 - inset - 0.05, H), paint)
    t = b.build(LABEL_MARGIN)
    t.variant = body
    return t


def van(rng: np.random.Generator, size=None) -> Template:
    """Lower body, tall box behind a short bonnet, four wheels."""
    l, w, h = size or sample_size("Van", rng)
    L, W, H = l - 2 * LABEL_MARGIN, w - 2 * LABEL_MARGIN, h - LABEL_MARGIN - LABEL_MARGIN_BOTTOM
    b = _Builder("Van")
    paint = float(rng.choice([0.2, 0.5, 0.7]))
    rw = 0.34
    for sx in (1, -1):
        for sy in (1, -1):
            b.add(CYL_Y, (sx * (L / 2 - 0.9), sy * (W / 2 - 0.12), rw), (rw, 0.11, rw), 0.05)
    belt = 0.45 * H
    b.box((-L / 2 + FACE_SETBACK, -W / 2, 0.5 * rw), (L / 2 - FACE_SETBACK, W / 2, belt), paint)
    bonnet = float(rng.uniform(0.5, 0.9))
    b.box((-L / 2 + FACE_SETBACK, -W / 2, belt), (L / 2 - bonnet - 0.5, W / 2, H), paint)
    _retro_reflectors(b, L, W, (0.5 * rw + 0.05, 0.5 * rw + 0.05 + PLATE[1]), None, 0.0,
                      front=True)
    _retro_reflectors(b, L, W, (0.5 * rw + 0.2, 0.5 * rw + 0.2 + PLATE[1]),
                      (belt + 0.1, belt + 0.5), 0.12, front=False)
    b.box((L / 2 - bonnet - 0.5, -W / 2 + 0.05, belt), (L / 2 - bonnet, W / 2 - 0.05, H - 0.1),
          GLASS_REFLECTIVITY, drop=GLASS_DROPOUT)
    return b.build(LABEL_MARGIN)


def truck(rng: np.random.Generator, size=None) -> Template:
    """Cab, cargo box, chassis, three axles."""
    l, w, h = size or sample_size("Truck", rng)
    L, W, H = l - 2 * LABEL_MARGIN, w - 2 * LABEL_MARGIN, h - LABEL_MARGIN - LABEL_MARGIN_BOTTOM
    b = _Builder("Truck")
    rw = 0.5
    for x in (L / 2 - 1.3, -L / 2 + 1.2, -L / 2 + 2.5):
        for sy in (1, -1):
            b.add(CYL_Y, (x, sy * (W / 2 - 0.2), rw), (rw, 0.18, rw), 0.05)
    cab = float(rng.uniform(1.9, 2.4))
    b.box((L / 2 - cab, -W / 2, 0.6), (L / 2 - FACE_SETBACK, W / 2, 0.82 * H),
          float(rng.choice([0.3, 0.6])))
    b.box((-L / 2 + FACE_SETBACK, -W / 2 + 0.3, 0.55), (L / 2 - cab, W / 2 - 0.3, 1.0), 0.1)
    b.box((-L / 2 + FACE_SETBACK, -W / 2, 1.0), (L / 2 - cab - 0.25, W / 2, H),
          float(rng.uniform(0.3, 0.7)))
    _retro_reflectors(b, L, W, (0.65, 0.65 + PLATE[1]), None, 0.0, front=True)
    _retro_reflectors(b, L, W, (0.7, 0.7 + PLATE[1]), (1.05, 1.25), 0.3, front=False)
    return b.build(LABEL_MARGIN)


def pedestrian(rng: np.random.Generator, size=None) -> Template:
    """Two legs (mid-stride), two arms (swinging), torso, head."""
    l, w, h = size or sample_size("Pedestrian", rng)
    L, W, H = l - 2 * LABEL_MARGIN, w - 2 * LABEL_MARGIN, h - LABEL_MARGIN - LABEL_MARGIN_BOTTOM
    b = _Builder("Pedestrian")
    cloth_lo = float(rng.uniform(0.08, 0.4))
    cloth_hi = float(rng.uniform(0.1, 0.5))
    r_leg, r_arm = 0.075, 0.045
    hip = 0.48 * H
    stride = (L / 2 - r_leg) * float(rng.uniform(0.4, 1.0))
    for s in (1, -1):
        b.add(CYL_Z, (s * stride, s * 0.09, hip / 2), (r_leg, r_leg, hip / 2), cloth_lo)
    sh = 0.81 * H
    arm_top, arm_bot = sh, 0.47 * H
    arm_y = max(W / 2 - r_arm, 0.13)
    for s in (1, -1):
        b.add(CYL_Z, (-s * (L / 2 - r_arm), s * arm_y, (arm_top + arm_bot) / 2),
              (r_arm, r_arm, (arm_top - arm_bot) / 2), cloth_hi)
    torso_y = max(min(0.2, arm_y - r_arm), 0.12)
    b.add(ELLIPSOID, (0.0, 0.0, (hip + sh) / 2 + 0.02), (0.14, torso_y, (sh - hip) / 2 + 0.06),
          cloth_hi)
    b.add(ELLIPSOID, (0.02, 0.0, H - 0.115), (0.1, 0.085, 0.115), 0.3)
    return b.build(LABEL_MARGIN)


def cyclist(rng: np.random.Generator, size=None) -> Template:
    """Bicycle (two thin wheels, frame, handlebar) and rider (legs, torso, arms, head)."""
    l, w, h = size or sample_size("Cyclist", rng)
    L, W, H = l - 2 * LABEL_MARGIN, w - 2 * LABEL_MARGIN, h - LABEL_MARGIN - LABEL_MARGIN_BOTTOM
    b = _Builder("Cyclist")
    r = min(0.34, L / 4.4)
    for s in (1, -1):
        b.add(CYL_Y, (s * (L / 2 - r), 0.0, r), (r, 0.025, r), 0.1)
    axle = L / 2 - r
    b.box((-axle, -0.03, r - 0.05), (axle, 0.03, r + 0.3), 0.3)  # frame
    bar_x = axle - 0.12
    bar_z = 0.58 * H
    b.box((bar_x - 0.03, -W / 2, bar_z - 0.02), (bar_x + 0.03, W / 2, bar_z + 0.02), 0.2)
    cloth = float(rng.uniform(0.1, 0.5))
    seat_x = -0.2
    saddle = 0.5 * H
    b.box((seat_x - 0.1, -0.16, r - 0.05), (seat_x + 0.25, 0.16, saddle), cloth)  # legs
    sh = 0.82 * H
    b.add(ELLIPSOID, (seat_x + 0.18, 0.0, (saddle + sh) / 2 + 0.03),
          (0.26, 0.18, (sh - saddle) / 2 + 0.06), cloth)
    for s in (1, -1):  # arms from the shoulders to the handlebar
        arm_y = s * (W / 2 - 0.09)
        b.box((seat_x + 0.25, arm_y - 0.04, bar_z), (bar_x, arm_y + 0.04, sh), cloth)
    b.add(ELLIPSOID, (seat_x + 0.33, 0.0, H - 0.115), (0.11, 0.09, 0.115), 0.3)
    return b.build(LABEL_MARGIN)


# --- clutter: not a target class --------------------------------------------------------
def building(length: float, depth: float, height: float, refl: float) -> Template:
    b = _Builder("Building")
    b.box((-length / 2, -depth / 2, 0.0), (length / 2, depth / 2, height), refl)
    return b.build(0.0)


def wall(length: float, thickness: float, height: float, refl: float) -> Template:
    b = _Builder("Wall")
    b.box((-length / 2, -thickness / 2, 0.0), (length / 2, thickness / 2, height), refl)
    return b.build(0.0)


def pole(rng: np.random.Generator) -> Template:
    """A street lamp (tall pole with a lamp head) or a sign post (short pole with a plate)."""
    b = _Builder("Pole")
    if rng.random() < 0.6:
        hgt, r = float(rng.uniform(5.0, 9.0)), float(rng.uniform(0.08, 0.14))
        b.add(CYL_Z, (0, 0, hgt / 2), (r, r, hgt / 2), 0.35)
        b.box((-0.2, -0.2, hgt), (1.2, 0.2, hgt + 0.2), 0.4)
    else:
        hgt, r = float(rng.uniform(2.2, 3.0)), 0.04
        b.add(CYL_Z, (0, 0, hgt / 2), (r, r, hgt / 2), 0.35)
        b.box((-0.02, -0.35, hgt - 0.7), (0.02, 0.35, hgt), 0.9)  # retro-reflective sign
    return b.build(0.0)


def tree(rng: np.random.Generator) -> Template:
    b = _Builder("Tree")
    r = float(rng.uniform(0.12, 0.3))
    trunk = float(rng.uniform(2.2, 4.0))
    b.add(CYL_Z, (0, 0, trunk / 2), (r, r, trunk / 2), 0.25)
    crx = float(rng.uniform(1.2, 2.4))
    crz = float(rng.uniform(1.2, 2.5))
    b.add(ELLIPSOID, (0, 0, trunk + 0.7 * crz), (crx, crx * float(rng.uniform(0.85, 1.0)), crz),
          0.35, drop=0.35)
    return b.build(0.0)


def bush(rng: np.random.Generator) -> Template:
    b = _Builder("Bush")
    rx, ry, rz = (float(rng.uniform(0.4, 1.4)), float(rng.uniform(0.4, 1.0)),
                  float(rng.uniform(0.3, 0.8)))
    b.add(ELLIPSOID, (0, 0, rz * 0.8), (rx, ry, rz), 0.35, drop=0.2)
    return b.build(0.0)


BUILDERS = {"Car": car, "Van": van, "Truck": truck, "Pedestrian": pedestrian, "Cyclist": cyclist}

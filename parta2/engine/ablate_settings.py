"""The settings of ``parta2 ablate``: the paper's ablation rows and the config of each.

Every :class:`Setting` is a set of config overrides on the small synthetic config (or
the free variant's model section) plus the paper's figures for it (:class:`PaperRow`)
and the setting it is compared with. Which tables and why: ``parta2.engine.ablate``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from parta2.config import apply_overrides, load_yaml
from parta2.errors import ConfigError

_CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ANCHOR_CONFIG = _CONFIGS / "parta2_anchor_synth_small.yaml"
FREE_CONFIG = _CONFIGS / "parta2_free_synth_small.yaml"
#: the class of the paper's ablation tables
CAR = "Car"


# --------------------------------------------------------------------------- the settings


@dataclass(frozen=True)
class PaperRow:
    """One row of a paper table: Car 3D AP (IoU 0.7, KITTI val, 11 recall positions).

    Attributes:
        table: "Table 2" (LaTeX order) and its label, e.g. "Table 2 (tab:roiaware)".
        row: the row as the paper labels it.
        car_3d: (easy, moderate, hard) AP.
        recall_100: proposal recall with 100 RoIs at 3D IoU 0.7 (Car, moderate), if given.
        other: per other class (easy, moderate, hard) 3D AP (IoU 0.5), if given (Table 6).
    """

    table: str
    row: str
    car_3d: tuple[float, float, float]
    recall_100: float | None = None
    other: dict[str, tuple[float, float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class Setting:
    """One ablation setting.

    Attributes:
        name: the ``--settings`` name (also the run folder).
        description: what it is, in a few words.
        overrides: ``key=value`` switches on top of the base config.
        variant: ``anchor`` or ``free`` (which small config's ``model`` section to start from).
        paper: the paper's row of this setting (None: not in the paper).
        reference: the setting it is compared with (None: it is the reference).
        paper_reference: the paper's row of the reference in the same table.
        default: run when ``--settings`` is not given.
    """

    name: str
    description: str
    overrides: tuple[str, ...] = ()
    variant: str = "anchor"
    paper: PaperRow | None = None
    reference: str | None = None
    paper_reference: PaperRow | None = None
    default: bool = True


# The paper's figures, copied from the tables of shared/paper/part-a2-paper.tex §4.1.
_T2 = "Table 2 (tab:roiaware)"
_T3 = "Table 3 (tab:roisize)"
_T4 = "Table 4 (tab:pa)"
_T6 = "Table 6 (tab:bu_part)"
_T7 = "Table 7 (tab:exp_part)"
_T8 = "Table 8 (tab:nms_score)"
_FULL_AP = (89.47, 79.47, 78.54)  # the same model in Tables 2, 3, 4, 6, 7, 8
FULL_T2 = PaperRow(_T2, "RoI-aware pool, sparse conv", _FULL_AP)
FULL_T3 = PaperRow(_T3, "14x14x14", _FULL_AP)
FULL_T4 = PaperRow(_T4, "14^3, sparse conv, down-sampling", _FULL_AP)
FULL_T6 = PaperRow(_T6, "Part-A2-anchor", _FULL_AP, recall_100=85.58,
                   other={"Cyclist": (88.31, 73.07, 70.20), "Pedestrian": (70.37, 63.84, 57.48)})
FULL_T7 = PaperRow(_T7, "stage I + stage II + part prediction", _FULL_AP, recall_100=84.33)
FULL_T8 = PaperRow(_T8, "3D IoU guided scoring", _FULL_AP)
STAGE1_T7 = PaperRow(_T7, "stage I + part prediction", (88.90, 78.54, 76.44), recall_100=80.99)


def _pool(n: int, ap: tuple[float, float, float]) -> Setting:
    return Setting(f"pool{n}", f"RoI-aware pooling {n}^3 (sparse conv, down-sampling)",
                   (f"model.roi_head.pool_size=[{n},{n},{n}]",), paper=PaperRow(_T3, f"{n}x{n}x{n}", ap),
                   reference="full", paper_reference=FULL_T3, default=False)


SETTINGS: tuple[Setting, ...] = (
    Setting("full", "Part-A2-anchor as in the paper (RoI-aware 14^3, sparse conv, part "
            "supervision, IoU scoring, two stages)", paper=FULL_T2),
    Setting("full_seed1", "the reference with train.seed=1 (seed-to-seed spread)",
            ("train.seed=1",), reference="full"),
    Setting("fixed_pool", "fixed-size RoI pooling (class mean size, 14^3)",
            ("model.roi_head.fixed_size_pooling=true",),
            paper=PaperRow(_T2, "RoI fixed-sized pool, sparse conv", (88.78, 78.61, 78.05)),
            reference="full", paper_reference=FULL_T2),
    Setting("fc", "RoI-aware 14^3 pooling + FC layers instead of sparse convs",
            ("model.roi_head.aggregation=fc",),
            paper=PaperRow(_T2, "RoI-aware pool, FCs", (89.46, 79.32, 78.77)),
            reference="full", paper_reference=FULL_T2),
    Setting("pool7_fc", "RoI-aware 7^3 pooling + FC layers",
            ("model.roi_head.pool_size=[7,7,7]", "model.roi_head.aggregation=fc"),
            paper=PaperRow(_T4, "7^3, FCs", (89.17, 79.11, 78.03)),
            reference="full", paper_reference=FULL_T4, default=False),
    Setting("pool7_conv", "RoI-aware 7^3 pooling + sparse convs, no down-sampling",
            ("model.roi_head.pool_size=[7,7,7]", "model.roi_head.downsample=false"),
            paper=PaperRow(_T4, "7^3, sparse conv", (89.24, 79.21, 78.11)),
            reference="full", paper_reference=FULL_T4, default=False),
    _pool(6, (89.02, 78.85, 78.04)),
    _pool(10, (89.44, 79.15, 78.42)),
    Setting("no_part", "no part-location supervision (canonical coordinates pooled)",
            ("model.use_part_supervision=false",),
            paper=PaperRow(_T7, "stage I + stage II, no part prediction", (89.23, 79.00, 77.66),
                           recall_100=82.92),
            reference="full", paper_reference=FULL_T7),
    Setting("stage1", "stage I only (proposals after NMS are the detections)",
            ("model.stage_one_only=true",), paper=STAGE1_T7,
            reference="full", paper_reference=FULL_T7),
    Setting("stage1_no_part", "stage I only, no part-location supervision",
            ("model.stage_one_only=true", "model.use_part_supervision=false"),
            paper=PaperRow(_T7, "stage I only, no part prediction", (88.48, 77.97, 75.84),
                           recall_100=80.90),
            reference="stage1", paper_reference=STAGE1_T7),
    Setting("cls_score", "classification score instead of IoU-guided scoring",
            ("model.roi_head.score_type=cls",),
            paper=PaperRow(_T8, "classification", (89.13, 78.81, 77.95)),
            reference="full", paper_reference=FULL_T8),
    Setting("free", "Part-A2-free (anchor-free bin-based proposals)", variant="free",
            paper=PaperRow(_T6, "Part-A2-free", (88.48, 78.96, 78.36), recall_100=81.54,
                           other={"Cyclist": (88.18, 73.35, 70.75),
                                  "Pedestrian": (70.73, 64.13, 57.45)}),
            reference="full", paper_reference=FULL_T6),
)
DEFAULT_SETTINGS: tuple[str, ...] = tuple(s.name for s in SETTINGS if s.default)
_BY_NAME = {s.name: s for s in SETTINGS}


def select_settings(names: str | list[str] | None) -> list[Setting]:
    """The settings named (comma-separated string or list; None: :data:`DEFAULT_SETTINGS`)."""
    if names is None or names == "":
        names = list(DEFAULT_SETTINGS)
    elif isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in names if n not in _BY_NAME]
    if unknown:
        raise ConfigError(f"--settings: unknown setting(s) {', '.join(unknown)}; known: "
                          + ", ".join(_BY_NAME))
    return [_BY_NAME[n] for n in dict.fromkeys(names)]


def setting_config(setting: Setting, base_config: str | Path | None = None,
                   overrides: list[str] | tuple[str, ...] = (), budget: int | None = None,
                   train_frames: int | None = None):
    """The validated ``engine.config.Config`` of one setting (module doc, "Config" / "Budget").

    Args:
        base_config: the anchor base YAML (default the small synthetic one).
        overrides: the user's ``--set`` list, applied before the setting's switches.
        budget / train_frames: with both, ``train.epochs`` becomes the fewest epochs
            holding ``budget`` steps of ``train.batch_size`` frames, and in-training
            evaluation is turned off.
    """
    from parta2.engine.config import config_from_dict

    data = load_yaml(base_config or ANCHOR_CONFIG)
    if setting.variant == "free":
        data = dict(data, model=load_yaml(FREE_CONFIG)["model"])
    data = apply_overrides(data, list(overrides) + list(setting.overrides))
    cfg = config_from_dict(data)
    if budget is not None and train_frames is not None:
        per_epoch = max(math.ceil(train_frames / cfg.train.batch_size), 1)
        cfg = config_from_dict(data, [f"train.epochs={max(math.ceil(budget / per_epoch), 1)}",
                                      "train.eval_split=''", "train.eval_every=0"])
    return cfg

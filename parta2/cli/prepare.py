"""``parta2 prepare``: the GT-sampling database of a dataset, either layout
(``data.database.build_database``).

The classes, the layout and how point files are read come from ``--config`` (its ``data``
section: ``classes``, ``format``, ``point_dims``, ``intensity_max``, ``ignore_classes``)
when given, with ``--classes``, ``--point-dims`` and ``--intensity-max`` over it; without
a config, the defaults (Car, Pedestrian, Cyclist; layout detected; 4 values per ``.bin``
point; KITTI's 0-1 intensities). The summary line names the layout and the intensity rule
when they are not KITTI's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from parta2.data.config import DataConfig
from parta2.data.database import build_database


def data_config_from_args(args, base: DataConfig | None = None) -> DataConfig:
    """``base`` (or ``DataConfig()``) with ``--point-dims`` / ``--intensity-max`` over it."""
    cfg = base if base is not None else DataConfig()
    changes = {}
    if getattr(args, "point_dims", None) is not None:
        changes["point_dims"] = args.point_dims
    if getattr(args, "intensity_max", None) is not None:
        changes["intensity_max"] = args.intensity_max
    try:
        return dataclasses.replace(cfg, **changes) if changes else cfg
    except ValueError as exc:
        from parta2.errors import ConfigError

        raise ConfigError(f"--point-dims / --intensity-max: {exc}") from exc


def prepare_from_args(args) -> int:
    """``parta2 prepare`` (arguments: see ``parta2.cli.build_parser``)."""
    base = None
    if getattr(args, "config", None):
        from parta2.engine.config import load_config

        base = load_config(args.config).data
    cfg = data_config_from_args(args, base)
    classes = ([c.strip() for c in args.classes.split(",") if c.strip()] if args.classes
               else (list(cfg.classes) if base is not None else None))
    print(build_database(Path(args.data), split=args.split, classes=classes,
                         progress=not args.quiet, cfg=cfg))
    return 0

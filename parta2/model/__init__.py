"""parta2.model — the Part-A² detector (stage I here; stage II in ``roi_head``).

``build_model(cfg: ModelConfig, class_names) -> PartA2``. The heavy modules are
imported lazily so that ``parta2.model.config`` stays importable on its own.
"""

from __future__ import annotations

__all__ = ["build_model", "PartA2", "ModelConfig"]


def __getattr__(name: str):
    if name == "build_model":
        from parta2.model.builder import build_model

        return build_model
    if name == "PartA2":
        from parta2.model.parta2 import PartA2

        return PartA2
    if name == "ModelConfig":
        from parta2.model.config import ModelConfig

        return ModelConfig
    raise AttributeError(f"module 'parta2.model' has no attribute {name!r}")

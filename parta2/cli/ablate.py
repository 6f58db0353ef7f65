"""``parta2 ablate``: the ablation settings trained and compared (``engine.ablate.run_ablation``)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from parta2.engine.ablate import run_ablation
from parta2.errors import ConfigError


def _parse_seeds(text: str | None) -> list[int] | None:
    if text is None or not text.strip():
        return None
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(f"--seeds: expected comma-separated integers, got {text!r}") from None


def ablate_from_args(args) -> int:
    """``parta2 ablate`` (arguments: see ``parta2.cli.build_parser``)."""
    result = run_ablation(
        Path(args.data), Path(args.out), budget=int(args.budget), base_config=args.config,
        settings=args.settings, overrides=list(args.overrides or []),
        seeds=_parse_seeds(getattr(args, "seeds", None)),
        device=getattr(args, "device", None),
        command="parta2 " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
    )
    print((Path(args.out) / "ablation.md").read_text())
    print(f"wrote {Path(args.out) / 'ablation.md'} and ablation.json "
          f"({len(result['settings'])} settings)")
    return 0

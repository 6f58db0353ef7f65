"""Checkpoints: one file per snapshot, written atomically, validated on load.

Two kinds, both ``torch.save`` d dicts loadable with ``weights_only=True`` (only
tensors and plain Python containers inside):

* **full** (``kind: "full"``, a run's ``last.pt``): everything ``--resume`` needs.
* **weights** (``kind: "weights"``, a run's ``best.pt``, :func:`export_weights`):
  what inference needs — no optimiser, scheduler, scaler or RNG state. A third of
  the size (the small synthetic config: 220 MB instead of 659 MB; Adam keeps two
  moments per weight) and what ``parta2 detect`` / ``evaluate`` read fastest.
  ``--resume`` refuses it (:func:`check_resumable`).

Contents::

    format        "parta2-checkpoint"
    version       CHECKPOINT_VERSION (int; 1 = before the two kinds, still read)
    kind          "full" or "weights"
    parta2_version
    config        the resolved run config as plain data (engine.config.Config)
    class_names   list[str]; label k is class_names[k - 1]
    model         model state_dict (DDP wrapper stripped)
    progress      {"epoch", "batch_in_epoch", "step", "best_value", "world_size"}:
                  ``epoch`` is the epoch in progress (0-based), ``batch_in_epoch``
                  the batches of it already consumed, ``step`` the global step
    metrics       the latest evaluation metrics (flat dict) or {}
    -- full only (TRAINING_KEYS):
    optimizer / scheduler / scaler   their state_dicts, or None
    rng           per-rank RNG states: list (index = rank) of
                  {"python", "numpy", "torch", "cuda"}
    -- both:
    digest        {"algorithm": "sha256", "weights": hex, "training": hex or None}:
                  SHA-256 of the entries above (tensor bytes included) in two
                  sections, everything but TRAINING_KEYS ("weights") and
                  TRAINING_KEYS ("training"). torch's zip reader does not check
                  CRCs, so a flipped byte in tensor data would otherwise load
                  silently. Version 1 files hold one BLAKE2b hex string over all.

Loading for inference (``load_checkpoint(..., for_inference=True)``) memory-maps
the file and reads and verifies only the "weights" section, so even a full
checkpoint's optimiser state is never read; the training entries are left out of
the returned dict.

The data order and the augmentation randomness are functions of
``(seed, epoch, sample index)`` (see ``engine.sampler``), so ``progress``
*is* the data-loader state. Writes go to a temporary file in the same folder,
which is flushed and fsync'ed, then ``os.replace`` d over the target and the
folder fsync'ed: a crash at any moment leaves either the old or the new file.
A hard kill in the middle of a write can leave the temporary
(``.<name>.<random>.tmp``, e.g. ``checkpoints/.last.pt.k3j9x2.tmp``, as large as a
checkpoint); training removes those of its run folder at its next start, with the
run's lock held (``engine.runlog.clean_stale_temporaries``).
"""

from __future__ import annotations

import hashlib
import os
import random
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch
from torch import nn

from parta2.errors import CheckpointError
from parta2.sparse import upgrade_model_state
from parta2.version import __version__

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "atomic_save",
    "atomic_write",
    "new_file_mode",
    "save_checkpoint",
    "save_weights",
    "export_weights",
    "load_checkpoint",
    "check_resumable",
    "is_resumable",
    "load_model_state",
    "capture_rng_state",
    "restore_rng_state",
    "unwrap_model",
    "payload_digest",
]

CHECKPOINT_FORMAT = "parta2-checkpoint"
CHECKPOINT_VERSION = 2
KIND_FULL = "full"
KIND_WEIGHTS = "weights"
TRAINING_KEYS = ("optimizer", "scheduler", "scaler", "rng")
_REQUIRED_KEYS = ("format", "version", "config", "class_names", "model")


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel / DataParallel wrapper (or ``model``)."""
    return getattr(model, "module", model)


def _fsync_dir(folder: Path) -> None:
    if os.name == "nt":  # directories cannot be opened for fsync on Windows
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def new_file_mode() -> int:
    """The mode ``open()`` gives a new file: 0o666 less the process umask (read from
    /proc where it can be: setting it to read it would change it for every thread)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path: str | Path, write: Callable[[BinaryIO], Any]) -> None:
    """Run ``write(fileobj)`` into a temp file beside ``path``, fsync, rename over ``path``.
    The file gets the mode a plain ``open()`` would give it (mkstemp's 0600 would make every
    checkpoint private to its writer, also in a shared run folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, new_file_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_save(obj: Any, path: str | Path) -> None:
    """``torch.save(obj, path)``, atomically (temp file + fsync + rename + dir fsync)."""
    atomic_write(path, lambda f: torch.save(obj, f))


# --------------------------------------------------------------------------- RNG


def capture_rng_state() -> dict:
    """The process's RNG states (python, numpy, torch CPU, torch CUDA) as plain data + tensors."""
    py = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else [],
    }
    return state


def restore_rng_state(state: dict) -> None:
    """Inverse of :func:`capture_rng_state`."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(
        (n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
         n["cached_gaussian"])
    )
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available():
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
        else:  # fewer/more GPUs than when saved: restore what matches
            for i, s in enumerate(cuda[: torch.cuda.device_count()]):
                torch.cuda.set_rng_state(s, i)


# --------------------------------------------------------------------------- save / load


def _digest_update(h, obj: Any) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())  # the buffer itself: no copy
    elif isinstance(obj, dict):
        h.update(b"D%d" % len(obj))
        for k in sorted(obj, key=repr):
            h.update(repr(k).encode())
            _digest_update(h, obj[k])
    elif isinstance(obj, (list, tuple)):
        h.update(b"L%d" % len(obj))
        for v in obj:
            _digest_update(h, v)
    else:
        h.update(repr(obj).encode())


def _section_digest(payload: dict, training: bool) -> str | None:
    keys = [k for k in payload if k != "digest" and (k in TRAINING_KEYS) == training]
    if training and not keys:
        return None
    h = hashlib.sha256()  # SHA-NI: 3-4x BLAKE2b's speed on current x86
    _digest_update(h, {k: payload[k] for k in keys})
    return h.hexdigest()


def payload_digest(payload: dict) -> dict:
    """The ``digest`` entry of a checkpoint payload (its own ``digest`` excluded)."""
    return {"algorithm": "sha256", "weights": _section_digest(payload, False),
            "training": _section_digest(payload, True)}


def _legacy_digest(payload: dict) -> str:
    """Version 1: one BLAKE2b over everything but ``digest``."""
    h = hashlib.blake2b(digest_size=16)
    _digest_update(h, {k: v for k, v in payload.items() if k != "digest"})
    return h.hexdigest()


def _verify_digest(ckpt: dict, path: Path, for_inference: bool) -> None:
    stored = ckpt.get("digest")
    if stored is None:
        return
    if isinstance(stored, str):  # version 1
        ok = stored == _legacy_digest(ckpt)
    elif isinstance(stored, dict) and stored.get("algorithm") == "sha256":
        ok = stored.get("weights") == _section_digest(ckpt, False) and (
            for_inference or stored.get("training") == _section_digest(ckpt, True))
    else:
        ok = False
    if not ok:
        raise CheckpointError(f"{path}: checkpoint is corrupt (content digest mismatch)")


def _payload(kind: str, model: nn.Module, config: dict, class_names: list[str],
             progress: dict | None, metrics: dict | None) -> dict:
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "parta2_version": __version__,
        "config": config,
        "class_names": list(class_names),
        "model": unwrap_model(model).state_dict(),
        "progress": dict(progress or {}),
        "metrics": dict(metrics or {}),
    }


def save_checkpoint(
    path: str | Path,
    *,
    model: nn.Module,
    config: dict,
    class_names: list[str],
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    scaler: Any = None,
    progress: dict | None = None,
    rng: list[dict] | None = None,
    metrics: dict | None = None,
) -> None:
    """Write a full (resumable) checkpoint atomically (see the module docstring).

    Args:
        model: the model (a DDP wrapper is unwrapped).
        config: the resolved run config as plain data (``config_to_dict(cfg)``).
        rng: per-rank RNG states (index = rank); default: this process's only.
    """
    payload = _payload(KIND_FULL, model, config, class_names, progress, metrics)
    payload.update({
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "scaler": scaler.state_dict() if scaler is not None else None,
        "rng": rng if rng is not None else [capture_rng_state()],
    })
    payload["digest"] = payload_digest(payload)
    atomic_save(payload, path)


def save_weights(
    path: str | Path,
    *,
    model: nn.Module,
    config: dict,
    class_names: list[str],
    progress: dict | None = None,
    metrics: dict | None = None,
) -> None:
    """Write a weights-only checkpoint atomically: the model, its config and class
    names, progress and metrics — no optimiser/scheduler/scaler/RNG state (not resumable)."""
    payload = _payload(KIND_WEIGHTS, model, config, class_names, progress, metrics)
    payload["digest"] = payload_digest(payload)
    atomic_save(payload, path)


def export_weights(src: str | Path, dst: str | Path) -> None:
    """The weights-only checkpoint of checkpoint ``src`` (either kind, any version) at ``dst``."""
    ckpt = load_checkpoint(src, for_inference=True)
    payload = {k: v for k, v in ckpt.items() if k not in TRAINING_KEYS and k != "digest"}
    payload.update({"version": CHECKPOINT_VERSION, "kind": KIND_WEIGHTS})
    payload["digest"] = payload_digest(payload)
    atomic_save(payload, dst)


def is_resumable(ckpt: dict) -> bool:
    """Whether ``ckpt`` holds the training state ``--resume`` needs (a full checkpoint)."""
    return ckpt.get("kind", KIND_FULL) == KIND_FULL and ckpt.get("optimizer") is not None


def check_resumable(ckpt: dict, path: str | Path) -> None:
    """Raise CheckpointError unless ``ckpt`` is a full checkpoint (see :func:`is_resumable`)."""
    if is_resumable(ckpt):
        return
    if ckpt.get("kind", KIND_FULL) == KIND_FULL:
        raise CheckpointError(f"{path}: the checkpoint holds no optimiser state and cannot be "
                              f"resumed")
    raise CheckpointError(
        f"{path}: a weights-only checkpoint (like best.pt: model weights for detect/"
        f"evaluate, no optimiser, scheduler or RNG state) cannot be resumed; --resume "
        f"needs the run's full checkpoint checkpoints/last.pt")


def is_zip_file(path: Path) -> bool:
    """Whether ``path`` is a zip archive (torch's default format, which ``mmap`` can read)."""
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu", *,
                    for_inference: bool = False) -> dict:
    """Read and validate a checkpoint (either kind).

    Args:
        for_inference: memory-map the file and read and verify only what inference
            needs: the returned dict lacks TRAINING_KEYS (a full checkpoint's optimiser
            state is neither read nor checked).
    Raises:
        CheckpointError: the file is missing, truncated or corrupt (unreadable
            archive, failed digest), not a parta2 checkpoint, or of a newer format.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        mmap = for_inference and is_zip_file(path)  # torch's mmap error hides "corrupt" otherwise
        with warnings.catch_warnings(record=True) as caught:  # torch's pickle-protocol notes
            warnings.simplefilter("always")
            ckpt = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as exc:  # torch raises RuntimeError/UnpicklingError/EOFError/...
        raise CheckpointError(
            f"{path}: not a readable parta2 checkpoint (truncated, corrupt or another kind of "
            f"file): {_load_failure(exc)}"
        ) from exc
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a parta2 checkpoint")
    missing = [k for k in _REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    if not isinstance(ckpt["version"], int) or ckpt["version"] > CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {ckpt['version']!r} is newer than this parta2 "
            f"supports ({CHECKPOINT_VERSION}); upgrade parta2"
        )
    _verify_digest(ckpt, path, for_inference)
    if for_inference:
        for key in TRAINING_KEYS:
            ckpt.pop(key, None)
    return ckpt


def _load_failure(exc: BaseException) -> str:
    """The reason in a ``torch.load`` error, without torch's advice to load unsafely.

    torch suggests re-running with ``weights_only=False`` (arbitrary code execution) or
    allow-listing globals; parta2 checkpoints never need either, so neither is passed on.
    """
    text = " ".join(str(exc).split())
    if "WeightsUnpickler error:" in text:  # not a pickle of tensors and plain data
        text = text.split("WeightsUnpickler error:", 1)[1].strip()
        text = text.split(". ", 1)[0].split(" Check the documentation", 1)[0].rstrip(".")
        return f"the safe loader refuses its content ({text or type(exc).__name__})"
    if isinstance(exc, EOFError):
        return "unexpected end of file"
    if "weights_only" in text or not text:
        return type(exc).__name__
    return text.split(". ", 1)[0].rstrip(".")


def load_model_state(model: nn.Module, ckpt: dict, source: str | Path = "checkpoint") -> None:
    """Load ``ckpt["model"]`` into ``model`` strictly.

    Raises:
        CheckpointError: keys missing or unexpected, or tensor shapes differ —
            the message lists (the first few of) them.
    """
    target = unwrap_model(model)
    state = upgrade_model_state(target, ckpt["model"])  # layouts changed since it was written
    own = target.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k} {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state))
        if hasattr(state[k], "shape") and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        for name, items in (("missing", missing), ("unexpected", unexpected), ("shape", shapes)):
            if items:
                more = f" (+{len(items) - 3} more)" if len(items) > 3 else ""
                parts.append(f"{name}: {', '.join(items[:3])}{more}")
        raise CheckpointError(
            f"{source}: the checkpoint does not match the model ({'; '.join(parts)})"
        )
    target.load_state_dict(state, strict=True)

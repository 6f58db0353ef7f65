"""Typed configuration: dataclasses <-> YAML, with ``--set key=value`` overrides.

A config is a tree of dataclasses. :func:`from_dict` builds one from plain
YAML data and rejects anything it does not know — an unknown key, a value of
the wrong type — with a :class:`~parta2.errors.ConfigError` naming the dotted
key, so that no setting is ever silently ignored.

Section dataclasses live next to the code they configure (for example
``parta2/data/config.py``); this module holds only the generic machinery and
the top-level :class:`Config` that groups the sections.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from parta2.errors import ConfigError

T = TypeVar("T")

__all__ = [
    "from_dict",
    "to_dict",
    "apply_overrides",
    "parse_override",
    "load_yaml",
    "save_yaml",
    "yaml_load",
]

# --------------------------------------------------------------------------- YAML reading

_FLOAT_TAG = "tag:yaml.org,2002:float"
# The numbers people write. PyYAML implements YAML 1.1, whose floats need a dot and a signed
# exponent, so ``1e-3``, ``1E5``, ``-.5`` and ``1.5e3`` would be strings; YAML 1.2 (and Python)
# read them as floats. Plain integers (``1_000`` included, as YAML 1.1) stay integers; YAML 1.1's
# sexagesimal floats (``1:30.0``) are not numbers here.
_FLOAT_RE = re.compile(
    r"""^(?:[-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?\.[0-9][0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)


class DuplicateKeyError(yaml.YAMLError):
    """A YAML mapping gives the same key twice (``line``: 1-based, of the second one)."""

    def __init__(self, key: Any, line: int, first_line: int) -> None:
        super().__init__(f"duplicate key {key!r} on line {line} (first given on line {first_line})")
        self.key, self.line, self.first_line = key, line, first_line


class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that reads YAML 1.2 floats and refuses duplicate mapping keys."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue  # "<<: *base" keys may be overridden: that is what merging is for
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:  # unhashable: SafeConstructor raises its own error
                    continue
                line = key_node.start_mark.line + 1
                if first is not None:
                    raise DuplicateKeyError(key, line, first)
                seen[key] = line
        return super().construct_mapping(node, deep)


_Loader.yaml_implicit_resolvers = {
    ch: [(tag, rx) for tag, rx in resolvers if tag != _FLOAT_TAG]
    for ch, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(_FLOAT_TAG, _FLOAT_RE, list("-+0123456789."))


def yaml_load(text: str) -> Any:
    """``yaml.safe_load`` with YAML 1.2 floats (``1e-3``) and duplicate keys refused.

    Raises:
        yaml.YAMLError: invalid YAML; :class:`DuplicateKeyError` for a repeated key.
    """
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Check/convert ``value`` against the annotation ``tp``; ``key`` names it in errors."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{key}: {value!r} matches none of {_type_name(tp)}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for {tp.__name__}, got {value!r}")
        return from_dict(tp, value, prefix=key)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item_tp = args[0] if args else Any
        items = [_convert(v, item_tp, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        ktp, vtp = args if args else (Any, Any)
        return {
            _convert(k, ktp, f"{key}.{k}"): _convert(v, vtp, f"{key}.{k}") for k, v in value.items()
        }
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type):
        if not isinstance(value, tp):
            raise ConfigError(f"{key}: expected {tp.__name__}, got {value!r}")
        return value
    return value


def _section_default(f: dataclasses.Field) -> Any:
    """The default instance of a section field, when it is not just its class's defaults.

    ``test: NMSConfig = field(default_factory=lambda: NMSConfig(9000, 100, None))`` has one;
    ``proposal: ProposalConfig = field(default_factory=ProposalConfig)`` has none (its class
    defaults are the section's, and building it here would run a parent's ``__post_init__``
    resolution too early).
    """
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING and not (
        isinstance(f.default_factory, type) and dataclasses.is_dataclass(f.default_factory)
    ):
        value = f.default_factory()
    else:
        return None
    return value if dataclasses.is_dataclass(value) and not isinstance(value, type) else None


def from_dict(cls: type[T], data: dict | None, prefix: str = "", base: Any = None) -> T:
    """Build dataclass ``cls`` from a plain mapping, validating every key.

    Missing keys take the defaults of the section: ``base``'s values when given,
    else the dataclass defaults. A partial mapping for a nested section is merged
    onto that section's own default (``proposal.test: {pre_max: 1024}`` keeps the
    test-time ``post_max`` 100, not the class default of the field type). Unknown
    keys raise :class:`ConfigError` naming the dotted key and listing the valid ones.
    """
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or cls.__name__}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(
            f"unknown config key {where}{unknown[0]!s}"
            f" (valid keys{' of ' + prefix if prefix else ''}: {', '.join(sorted(fields))})"
        )
    kwargs = {}
    if base is not None:
        kwargs = {name: copy.deepcopy(getattr(base, name)) for name in fields if name not in data}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        section = getattr(base, name) if base is not None else _section_default(fields[name])
        if isinstance(value, dict) and dataclasses.is_dataclass(section):
            kwargs[name] = from_dict(type(section), value, prefix=key, base=section)
        else:
            kwargs[name] = _convert(value, hints[name], key)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{prefix or cls.__name__}: {exc}") from exc


def to_dict(obj: Any) -> Any:
    """Dataclass tree -> plain YAML-safe data (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"model.roi_head.pool_size=[7,7,7]"`` -> (["model", "roi_head", "pool_size"], [7, 7, 7]).

    The value is parsed as YAML (:func:`yaml_load`), so numbers (``1e-3`` too),
    booleans, lists and ``null`` work.
    """
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = yaml_load(raw) if raw.strip() else ""
    except DuplicateKeyError as exc:
        raise ConfigError(f"--set {text!r}: duplicate key {exc.key!r} in the value") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: value is not valid YAML ({exc})") from exc
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``key=value`` overrides to plain config data (returns a new dict).

    Intermediate mappings are created as needed; whether the key exists is
    checked afterwards by :func:`from_dict`, which names it if not.
    """
    out = copy.deepcopy(data) if data else {}
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for part in path[:-1]:
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {text!r}: {part} is not a section")
            node = nxt
        node[path[-1]] = value
    return out


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping (:func:`yaml_load`); errors name the file.

    Raises:
        ConfigError: no such file, unreadable, not UTF-8, invalid YAML, a
            duplicate key (named with its line), empty, or not a mapping.
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}:{line}: config file is not UTF-8 text") from None
    try:
        data = yaml_load(text)
    except DuplicateKeyError as exc:
        raise ConfigError(f"{path}:{exc.line}: duplicate key {exc.key!r} "
                          f"(first given on line {exc.first_line})") from exc
    except yaml.YAMLError as exc:
        detail = " ".join(str(exc).split())
        raise ConfigError(f"{path}: invalid YAML ({detail})") from exc
    if data is None:
        raise ConfigError(f"config file {path} is empty (it holds no settings; "
                          "configs/ has complete ones)")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def save_yaml(obj: Any, path: str | Path) -> None:
    """Write a dataclass tree (or plain data) as YAML."""
    Path(path).write_text(yaml.safe_dump(to_dict(obj), sort_keys=False))

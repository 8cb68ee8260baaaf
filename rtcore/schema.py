"""The typed-config machinery: YAML in, frozen dataclasses out, validated once.

``rtcore.config`` defines every section of the controller's config tree with it; the
scenario's sections (paths, plant, sensors, faults) use it too.


Every section is a frozen dataclass. ``parse(cls, mapping, file=...)`` walks the
dataclass fields, checks types, ranges and unknown keys, and raises one
``ConfigError`` naming the file and the key path (``controller.kp[1]``). Nothing
downstream re-validates: a config object that exists is a valid one.

Field metadata understood by ``parse``:
  ``min`` / ``max``      inclusive numeric bounds (applied to every element of a tuple)
  ``gt``                 exclusive lower bound
  ``len``                required length of a tuple
  ``doc``                one line, shown by ``rtcore config --explain``

A dataclass whose keys depend on its values (a fault's ``kind`` decides whether it takes
``link`` or ``joint``) defines ``_keys(self) -> Keys``: the keys this instance takes and what
a message calls it. ``parse`` refuses a given key outside them, naming it, and
``to_plain`` writes only them, so that what it writes parses again.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

import rtcore.config_files

# The shipped config/ folder, wherever the package is installed (an editable install maps it
# to the checkout's config/).
CONFIG_DIR = Path(rtcore.config_files.__file__).resolve().parent


class ConfigError(Exception):
    """A config file is wrong; ``str()`` names the file and the key path."""

    def __init__(self, file: str | Path | None, key: str, message: str):
        self.file = str(file) if file is not None else "<config>"
        self.key = key
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        where = f"{self.file}: {self.key}" if self.key else self.file
        return f"{where}: {self.message}"


@dataclasses.dataclass(frozen=True)
class Keys:
    """The keys one instance of a dataclass takes, when not all of its fields (``_keys``)."""

    names: frozenset[str]
    subject: str            # what a message calls the instance: "a torque_derating fault"


def spec(default: Any = dataclasses.MISSING, *, doc: str = "", **bounds: Any) -> Any:
    """A dataclass field with validation metadata (see module docstring)."""
    meta = dict(bounds, doc=doc)
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple or a default_factory for mutable defaults")
    return dataclasses.field(default=default, metadata=meta)


class _Loader(yaml.SafeLoader):
    """YAML with numbers as people write them (YAML 1.2's core schema, and ``_`` between
    digits): ``1e6``, ``1.0e12``, ``1_000``, ``-2E-3`` are numbers, where PyYAML's YAML 1.1
    rules read the first two as strings and ``013`` as octal 11, ``1:30`` as 90."""


_INT = r"[-+]?(?:0|[1-9][0-9_]*)|0x[0-9a-fA-F_]+|0o[0-7_]+"
_EXP = r"[eE][-+]?[0-9]+"
_FLOAT = (rf"[-+]?(?:\.[0-9][0-9_]*(?:{_EXP})?|[0-9][0-9_]*(?:\.[0-9_]*(?:{_EXP})?|{_EXP}))"
          r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN)")
_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver("tag:yaml.org,2002:int", re.compile(f"^(?:{_INT})$"), list("-+0123456789"))
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", re.compile(f"^(?:{_FLOAT})$"), list("-+.0123456789"))


def _construct_int(loader, node) -> int:
    text = loader.construct_scalar(node).replace("_", "")
    if text.startswith(("0x", "0o")):
        return int(text[2:], 16 if text[1] == "x" else 8)
    return int(text)


def _construct_float(loader, node) -> float:
    text = loader.construct_scalar(node).replace("_", "").lower()
    if text.endswith((".inf", ".nan")):
        return float(text.replace(".", ""))
    return float(text)


_Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)
_Loader.add_constructor("tag:yaml.org,2002:float", _construct_float)


def parse_yaml(text: str):
    """``text`` as YAML with numbers as people write them (``_Loader``)."""
    return yaml.load(text, Loader=_Loader)  # noqa: S506  (a SafeLoader: no Python objects)


def load_yaml(path: str | Path) -> dict:
    """Read one YAML mapping; a missing, unreadable or non-mapping file is a ConfigError."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(path, "", "file not found") from None
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"not UTF-8 text (byte {exc.start}): not a YAML file") from None
    try:
        data = parse_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(path, "", f"not valid YAML{at}: {getattr(exc, 'problem', exc)}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(path, "", f"expected a mapping at the top level, got {type(data).__name__}")
    return data


def _join(key: str, child: str | int) -> str:
    if isinstance(child, int):
        return f"{key}[{child}]"
    return f"{key}.{child}" if key else child


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_bounds(value: float, meta: Mapping[str, Any], file: Any, key: str) -> None:
    if "min" in meta and value < meta["min"]:
        raise ConfigError(file, key, f"{value} is below the minimum {meta['min']}")
    if "max" in meta and value > meta["max"]:
        raise ConfigError(file, key, f"{value} is above the maximum {meta['max']}")
    if "gt" in meta and not value > meta["gt"]:
        raise ConfigError(file, key, f"{value} must be greater than {meta['gt']}")


def _convert(tp: Any, value: Any, meta: Mapping[str, Any], file: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, meta, file, key)
        raise TypeError(f"unsupported union {tp}")
    if origin is typing.Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(file, key, f"{value!r} is not one of {choices}")
        return value
    if dataclasses.is_dataclass(tp):
        return parse(tp, value, file=file, key=key)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            choices = ", ".join(repr(m.value) for m in tp)
            raise ConfigError(file, key, f"{value!r} is not one of {choices}") from None
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(file, key, f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(value)
        else:
            elem_types = list(args)
            if len(value) != len(elem_types):
                raise ConfigError(file, key, f"expected {len(elem_types)} items, got {len(value)}")
        if "len" in meta and len(value) != meta["len"]:
            raise ConfigError(file, key, f"expected {meta['len']} items, got {len(value)}")
        return tuple(
            _convert(t, v, meta, file, _join(key, i)) for i, (t, v) in enumerate(zip(elem_types, value))
        )
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"expected a mapping, got {type(value).__name__}")
        kt, vt = args
        return {
            _convert(kt, k, {}, file, _join(key, str(k))): _convert(vt, v, meta, file, _join(key, str(k)))
            for k, v in value.items()
        }
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, f"expected an integer, got {value!r}")
        _check_bounds(value, meta, file, key)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(file, key, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(file, key, f"expected a finite number, got {value!r}")
        _check_bounds(value, meta, file, key)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a string, got {value!r}")
        return value
    if tp is Any:
        return value
    raise TypeError(f"config field {key}: unsupported type {_type_name(tp)}")


def parse(cls: type, data: Any, *, file: Any = None, key: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from a mapping, validating every key.

    Unknown keys, missing required keys, wrong types and out-of-range values raise
    ``ConfigError(file, key_path, message)``. After the fields, a dataclass may
    define ``_validate(self, file, key)`` for cross-field rules.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(file, key, f"expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(file, _join(key, str(unknown[0])), f"unknown key (known keys: {known})")
    values = {}
    for name, f in fields.items():
        sub = _join(key, name)
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(file, sub, "missing required key")
            continue
        values[name] = _convert(hints[name], data[name], f.metadata, file, sub)
    obj = cls(**values)
    keys = getattr(obj, "_keys", None)
    if keys is not None:
        taken = keys()
        extra = [k for k in data if k not in taken.names]
        if extra:
            raise ConfigError(file, _join(key, str(extra[0])), f"not a key of {taken.subject} "
                                                              f"(its keys: {', '.join(sorted(taken.names))})")
    check = getattr(obj, "_validate", None)
    if check is not None:
        check(file, key)
    return obj


def to_plain(obj: Any) -> Any:
    """The inverse of ``parse``: dataclasses, enums and tuples to YAML/JSON-able data."""
    if dataclasses.is_dataclass(obj):
        keys = obj._keys().names if hasattr(obj, "_keys") else None
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if keys is None or f.name in keys}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    return obj


def load_named(cls: type, name_or_file: str | Path, folder: Path, what: str) -> Any:
    """A shipped ``what`` by name (``folder``/NAME.yaml) or a YAML file path, parsed as the
    dataclass ``cls`` with its ``source`` field set to the file (a reserved key in the file)."""
    p = Path(name_or_file)
    if p.suffix not in (".yaml", ".yml"):
        p = folder / f"{name_or_file}.yaml"
        if not p.exists():
            shipped = ", ".join(sorted(q.stem for q in folder.glob("*.yaml")))
            raise ConfigError(p, "", f"no {what} named {str(name_or_file)!r} (shipped: {shipped})")
    data = load_yaml(p)
    if "source" in data:
        raise ConfigError(p, "source", "reserved key")
    return dataclasses.replace(parse(cls, data, file=p), source=str(p))

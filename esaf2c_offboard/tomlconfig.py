"""One TOML loader for every config of the house: frozen dataclasses driven by their field metadata.

Each field declares its limits and its doc once with :func:`option`; :func:`build` walks a parsed
TOML table into the dataclass, checking types, ranges and choices, and every error is a
``ConfigError`` naming the key path (``failsafe.position_max_age_s``). The app's config, the
simulated environment and vehicle, the SITL and the study all load through here.

Types understood: ``float`` (ints accepted, finite only), ``int``, ``bool``, ``str``, a nested
dataclass (a TOML table), ``tuple[T, ...]`` and fixed ``tuple[A, B, ...]`` (TOML arrays),
``dict[str, T]`` (a table of T; ``dict[str, Any]`` is kept as given), ``T | None`` (absent or the
empty string means None) and ``Any`` (kept as given). A field whose metadata has ``parse`` gets
the raw value through that function first (a ValueError there names the key too). Errors raised
by a dataclass's own ``__post_init__`` are reported with the table's path. A table given for a nested
dataclass overrides that field's default key by key (a field may default to an instance other than
its class's defaults: each autopilot flavour's rules). A field whose metadata has
``table`` is written inside that sub-table of its dataclass's table (``[sitl] speed`` for a top-level
``speed``). A dataclass made in code, not read from TOML, checks its fields the same way by calling
:func:`validate` in its ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import field
from pathlib import Path
from typing import Any, TypedDict

T = typing.TypeVar("T")


class LowLimits(TypedDict, total=False):
    """The lower-range keywords of :func:`option`, for a set shared by many fields (``**_POS``) that may add ``hi``."""

    lo: float
    lo_open: bool


class Limits(LowLimits, total=False):
    """The range keywords of :func:`option`, for a set of them shared by many fields."""

    hi: float
    hi_open: bool


class ConfigError(ValueError):
    """A config file, key or override that is not valid; the message names the key path."""


def option(default: Any = dataclasses.MISSING, lo: float | None = None, hi: float | None = None, *,
           lo_open: bool = False, hi_open: bool = False, choices: tuple[str, ...] | None = None, doc: str = "",
           min_len: int = 0, parse: Callable[[Any], Any] | None = None, table: str | None = None,
           default_factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field with its limits (``lo``/``hi``, ``lo_open``/``hi_open``: strict), ``choices``, ``doc``.

    ``min_len``: the fewest entries a list field may have; ``parse``: a converter of the raw TOML value;
    ``table``: the sub-table the key is written in.

    Mutable defaults (dicts, lists) are copied per instance; tuples and frozen dataclasses are shared.
    """
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open, "choices": choices, "doc": doc,
            "parse": parse, "min_len": min_len, "table": table}
    if default_factory is not None:
        return field(default_factory=default_factory, metadata=meta)
    if isinstance(default, dict):
        return field(default_factory=lambda: dict(default), metadata=meta)
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def check_range(path: str, value: float, meta: Mapping[str, Any]) -> None:
    """ConfigError naming ``path`` unless ``value`` is inside the field's ``lo``/``hi`` limits."""
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        op = ">" if meta.get("lo_open") else ">="
        raise ConfigError(f"{path}: expected a value {op} {lo:g}, got {value!r}")
    if hi is not None and (value > hi or (meta.get("hi_open") and value == hi)):
        op = "<" if meta.get("hi_open") else "<="
        raise ConfigError(f"{path}: expected a value {op} {hi:g}, got {value!r}")


def _scalar(path: str, value: Any, tp: Any, meta: Mapping[str, Any]) -> Any:
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
    elif tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{path}: expected one of {', '.join(choices)}, got {value!r}")
        return value
    elif tp is Any:
        return value
    else:
        raise ConfigError(f"{path}: cannot read a value of type {tp!r} from TOML")
    check_range(path, value, meta)
    return value


def _value(path: str, value: Any, tp: Any, meta: Mapping[str, Any], default: Any = None) -> Any:
    parse = meta.get("parse")
    if parse is not None:
        try:
            return parse(value)
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{path}: {exc}") from None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return build(tp, value, path, default if isinstance(default, tp) else None)
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or value == "":
            if len(members) < len(typing.get_args(tp)):
                return None
        if len(members) == 1:
            return _value(path, value, members[0], meta)
        for arg in members:
            try:
                return _value(path, value, arg, meta)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: expected one of {', '.join(_type_name(a) for a in members)}, got {value!r}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            if len(value) < meta.get("min_len", 0):
                n = meta["min_len"]
                raise ConfigError(f"{path}: expected at least {'one entry' if n == 1 else f'{n} entries'}, "
                                  f"got {len(value)}")
            return tuple(_value(f"{path}[{i}]", v, args[0], meta) for i, v in enumerate(value))
        if len(value) != len(args):
            what = "numbers" if all(a in (int, float) for a in args) else "values"
            raise ConfigError(f"{path}: expected {len(args)} {what}, got {len(value)}")
        return tuple(_value(f"{path}[{i}]", v, a, meta) for i, (v, a) in enumerate(zip(value, args)))
    if origin in (dict, Mapping, typing.Mapping) or tp in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        args = typing.get_args(tp)
        inner = args[1] if len(args) == 2 else Any
        if inner is Any:
            return dict(value)
        return {str(k): _value(_join(path, str(k)), v, inner, meta) for k, v in value.items()}
    return _scalar(path, value, tp, meta)


def _type_name(tp: Any) -> str:
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(tp, str(tp))


def build(cls: type[T], data: Any, path: str = "", base: T | None = None) -> T:
    """The dataclass ``cls`` from a TOML table ``data``; fields not given keep their defaults (or ``base``'s).

    ConfigError naming the key path on an unknown key, a wrong type, a value out of its limits or an
    error of the dataclass's own checks.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or 'config'}: expected a table, got {data!r}")
    hints = _hints(cls)
    names = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]  # cls: a dataclass
    kwargs = {name: _value(key_path, value, hints[name], names[name].metadata, _default(names[name]))
              for name, key_path, value in _keys(names, data, path)}
    try:
        return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)  # type: ignore[type-var]
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{path or cls.__name__}: {exc}") from None


def _keys(names: Mapping[str, dataclasses.Field[Any]], data: Mapping[str, Any],
          path: str) -> list[tuple[str, str, Any]]:
    """(field, key path, raw value) of each key of ``data``, looking inside the fields' ``table`` sub-tables."""
    def known(table: str | None) -> list[str]:
        return [n for n, f in names.items() if f.metadata.get("table") == table]
    tables: list[str] = sorted({f.metadata["table"] for f in names.values() if f.metadata.get("table") is not None})
    top = known(None)
    unknown = sorted(set(data) - set(top) - set(tables))
    if unknown:
        raise ConfigError(f"{_join(path, unknown[0])}: unknown key (known: {', '.join(top + tables)})")
    out = [(key, _join(path, key), value) for key, value in data.items() if key not in tables]
    for table in tables:
        sub = data.get(table, {})
        where = _join(path, table)
        if not isinstance(sub, Mapping):
            raise ConfigError(f"{where}: expected a table, got {sub!r}")
        inner = known(table)
        unknown = sorted(set(sub) - set(inner))
        if unknown:
            raise ConfigError(f"{_join(where, unknown[0])}: unknown key (known: {', '.join(inner)})")
        out += [(key, _join(where, key), value) for key, value in sub.items()]
    return out


def _default(f: dataclasses.Field[Any]) -> Any:
    """The field's default value (made by its factory), or None."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


@functools.cache
def _cached_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _hints(cls: type) -> dict[str, Any]:
    """The resolved type hints of dataclass ``cls``, cached per class."""
    return _cached_hints(cls)


def validate(obj: Any) -> None:
    """Check the fields of dataclass ``obj`` made in code against their metadata, as :func:`build` checks TOML.

    For a ``__post_init__``: ConfigError naming the field; ints become floats and lists tuples in place
    (on a frozen instance too). Fields with ``parse`` are left to it (it reads TOML, not code's values).
    """
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        if f.metadata.get("parse") is None:
            object.__setattr__(obj, f.name, _value(f.name, getattr(obj, f.name), hints[f.name], f.metadata))


def read_toml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """A TOML file as a dict; ConfigError naming the file when it cannot be read or parsed."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{what} file {str(path)!r}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} file {str(path)!r}: not valid TOML ({exc})") from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"section.key=value"`` -> (key path, value); the value is TOML, else a bare string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def merge(data: dict[str, Any], path: list[str], value: Any) -> None:
    """Set ``data[path[0]][path[1]]... = value`` in place, creating tables on the way."""
    node = data
    for part in path[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{'.'.join(path)}: {part} is not a table")
        node = child
    node[path[-1]] = value


def to_toml_data(obj: Any) -> Any:
    """A dataclass (or nested values) as plain TOML-ready data: tuples become lists, None is dropped."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is not None:
                out[f.name] = to_toml_data(v)
        return out
    if isinstance(obj, Mapping):
        return {str(k): to_toml_data(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (tuple, list)):
        return [to_toml_data(v) for v in obj]
    return obj

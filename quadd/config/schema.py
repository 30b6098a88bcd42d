"""Validation of TOML tables against frozen dataclass sections.

A section is a frozen dataclass whose fields are declared with :func:`param`: default (the
paper's value), unit, one-line doc and bounds. :func:`build` turns a TOML table into an
instance, refusing unknown keys, wrong types and out-of-range values with a
:class:`ConfigError` that names the dotted key.

Supported field types: ``bool``, ``int``, ``float`` (an int is accepted), ``str``,
``tuple[T, ...]`` and fixed ``tuple[T, T, …]`` of those, ``dict[str, T]``, a nested section,
and ``X | None`` (TOML has no null: absence means the default).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any


class ConfigError(ValueError):
    """A bad configuration value; ``key`` is the dotted key, ``why`` the reason, ``source``
    the file it came from ("" if none)."""

    def __init__(self, key: str, why: str, source: str = "") -> None:
        super().__init__(f"{key}: {why}")
        self.key = key
        self.why = why
        self.source = source

    def line(self) -> str:
        """The one line the CLI prints: ``FILE: KEY: WHY`` (the key once if it is the file)."""
        parts = [self.source] if self.source and self.source != self.key else []
        return ": ".join([*parts, self.key, " ".join(self.why.split())])


class FieldError(ValueError):
    """A section's own cross-field check failed: ``field`` is the key within the section
    (dotted below it, e.g. ``rates_hz.imu.sample``), ``why`` the reason. :func:`build`
    turns it into a :class:`ConfigError` with the section's prefix."""

    def __init__(self, field: str, why: str) -> None:
        super().__init__(f"{field}: {why}")
        self.field = field
        self.why = why


def param(
    default: Any,
    *,
    unit: str = "",
    doc: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[Any, ...] | None = None,
) -> Any:
    """Declare a config field with its default, unit, doc string and bounds."""
    meta = {"unit": unit, "doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices}
    if isinstance(default, (list, dict)):
        frozen = tuple(default) if isinstance(default, list) else types.MappingProxyType(default)
        return dataclasses.field(default_factory=lambda: frozen, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def require_order(obj: Any, first: str, second: str, strict: bool = False) -> None:
    """Raise :class:`FieldError` at ``first`` unless field ``first`` ≤ ``second`` (< if
    strict): a section's ``__post_init__`` cross-check."""
    a, b = getattr(obj, first), getattr(obj, second)
    if a > b or (strict and a == b):
        raise FieldError(first, f"{a} is {'not below' if strict else 'after'} {second} {b}")


def section(default_factory: type) -> Any:
    """Declare a nested section field."""
    return dataclasses.field(default_factory=default_factory, metadata={"section": True})


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, value: Any, tp: Any, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _coerce(key, value, inner[0], meta)
        raise TypeError(f"unsupported union type for {key}")
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"expected a table, got {type(value).__name__}")
        return build(tp, value, prefix=key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                raise ConfigError(key, f"expected an array of {len(args)} values, got {len(value)}")
            elem_types = list(args)
        pairs = enumerate(zip(value, elem_types, strict=True))
        return tuple(_coerce(f"{key}[{i}]", v, t, meta) for i, (v, t) in pairs)
    if origin in (dict, Mapping) or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"expected a table, got {type(value).__name__}")
        vt = args[1] if args else Any
        out = {}
        for k, v in value.items():
            out[str(k)] = v if vt is Any else _coerce(f"{key}.{k}", v, vt, meta)
        return types.MappingProxyType(out)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        _check_bounds(key, value, meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(key, f"expected a finite number, got {value!r}")
        _check_bounds(key, value, meta)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        _check_bounds(key, value, meta)
        return value
    raise TypeError(f"unsupported config type {_type_name(tp)} for {key}")


def _check_bounds(key: str, value: Any, meta: Mapping[str, Any]) -> None:
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
    if isinstance(value, str):
        return
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if meta.get("ge") is not None and not value >= meta["ge"]:
        raise ConfigError(key, f"must be ≥ {meta['ge']}{unit}, got {value}")
    if meta.get("gt") is not None and not value > meta["gt"]:
        raise ConfigError(key, f"must be > {meta['gt']}{unit}, got {value}")
    if meta.get("le") is not None and not value <= meta["le"]:
        raise ConfigError(key, f"must be ≤ {meta['le']}{unit}, got {value}")
    if meta.get("lt") is not None and not value < meta["lt"]:
        raise ConfigError(key, f"must be < {meta['lt']}{unit}, got {value}")


def build(cls: type, table: Mapping[str, Any], prefix: str = "") -> Any:
    """Build section ``cls`` from TOML ``table``; missing keys take their defaults.

    Raises:
        ConfigError: naming the dotted key of the first unknown key or bad value.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            raise ConfigError(dotted, "unknown key")
        kwargs[key] = _coerce(dotted, value, hints[key], fields[key].metadata)
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except FieldError as exc:
        raise ConfigError(f"{prefix}.{exc.field}" if prefix else exc.field, exc.why) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(prefix or cls.__name__, str(exc)) from None
    return obj


def to_table(obj: Any) -> dict[str, Any]:
    """The section ``obj`` as a plain nested dict (TOML-able)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_table(v)
        elif isinstance(v, Mapping):
            out[f.name] = dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        elif v is not None:
            out[f.name] = v
    return out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + " }"
    raise TypeError(type(v))


def dump_toml(obj: Any, prefix: str = "") -> str:
    """TOML text of section ``obj`` with units and docs as comments."""
    lines: list[str] = []
    subs: list[tuple[str, Any]] = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            subs.append((f.name, v))
            continue
        if v is None:
            continue
        comment = f.metadata.get("doc", "")
        if f.metadata.get("unit"):
            comment = f"[{f.metadata['unit']}] {comment}".strip()
        val = _toml_value(v if not isinstance(v, Mapping) else dict(v))
        lines.append(f"{f.name} = {val}" + (f"  # {comment}" if comment else ""))
    text = ""
    if prefix:
        text += f"[{prefix}]\n"
    text += "\n".join(lines) + ("\n" if lines else "")
    for name, v in subs:
        text += "\n" + dump_toml(v, f"{prefix}.{name}" if prefix else name)
    return text

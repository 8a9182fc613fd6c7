"""Strict TOML -> frozen dataclass loading.

Every field of a config dataclass is typed; ``field(metadata=...)`` may add ``min``, ``max``
(inclusive), ``gt`` (exclusive lower bound), ``choices`` and ``unit``.  Unknown keys, missing keys,
wrong types, NaN/inf and out-of-range values raise :class:`~shared.errors.ConfigError` that names
the dotted field path and the bad value.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

from shared.errors import ConfigError

T = TypeVar("T")


def _join(path: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{path}[{name}]"
    return f"{path}.{name}" if path else name


def _convert(tp: Any, value: Any, path: str, meta: typing.Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        members = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(members[0], value, path, meta)
    if origin is typing.Literal:
        if value not in get_args(tp):
            raise ConfigError(path, f"must be one of {list(get_args(tp))}", value)
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(path, "must be a table", value)
        return build(tp, value, path)
    if origin in (tuple, list):
        args = get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(path, "must be an array", value)
        if origin is tuple and args and args[-1] is not Ellipsis and len(args) != len(value):
            raise ConfigError(path, f"must have exactly {len(args)} elements", value)
        if origin is tuple and args and args[-1] is not Ellipsis:
            items: list[Any] = [_convert(a, v, _join(path, i), meta) for i, (a, v) in enumerate(zip(args, value))]
        else:
            elem = args[0] if args else Any
            items = [_convert(elem, v, _join(path, i), meta) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(path, "must be a table", value)
        _, vt = get_args(tp)
        return {str(k): _convert(vt, v, _join(path, str(k)), meta) for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, "must be a number", value)
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(path, "must be finite", value)
        _check_range(value, path, meta)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, "must be an integer", value)
        _check_range(value, path, meta)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, "must be true or false", value)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, "must be a string", value)
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            raise ConfigError(path, f"must be one of {list(choices)}", value)
        return value
    if tp is Any:
        return value
    raise TypeError(f"unsupported config type {tp!r} at {path}")


def _check_range(value: float, path: str, meta: typing.Mapping[str, Any]) -> None:
    unit = f" {meta['unit']}" if "unit" in meta else ""
    if "min" in meta and value < meta["min"]:
        raise ConfigError(path, f"must be >= {meta['min']}{unit}", value)
    if "max" in meta and value > meta["max"]:
        raise ConfigError(path, f"must be <= {meta['max']}{unit}", value)
    if "gt" in meta and value <= meta["gt"]:
        raise ConfigError(path, f"must be > {meta['gt']}{unit}", value)


def build(cls: type[T], data: typing.Mapping[str, Any], path: str = "") -> T:
    """Build dataclass ``cls`` from a mapping, strictly; then call its ``validate()`` if present."""
    if not isinstance(data, dict):
        raise ConfigError(path or "<root>", "must be a table", data)
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    retired: typing.Mapping[str, str] = getattr(cls, "_retired", {})  # fields a class dropped: say why
    for name in unknown:
        if name in retired:
            raise ConfigError(_join(path, name), retired[name], data[name])
    if unknown:
        raise ConfigError(_join(path, unknown[0]), f"unknown field (known: {', '.join(sorted(fields))})",
                          data[unknown[0]])
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], _join(path, name), f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(_join(path, name), "missing required field")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError as exc:
            if path and not exc.field.startswith(path):
                raise ConfigError(_join(path, exc.field), exc.problem, exc.value) from None
            raise
    return obj


def _read_toml(p: Path) -> dict[str, Any]:
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError("<file>", f"cannot read: {exc.strerror}", str(p), source=str(p)) from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError("<file>", "is not UTF-8 text", source=str(p)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<toml>", f"syntax error: {exc}", source=str(p)) from None


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_layered(file: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The TOML table of ``file``; a top-level ``extends = "base.toml"`` (relative to the file) is loaded
    first and this file's tables are merged over it, key by key."""
    p = Path(file)
    data = _read_toml(p)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError("extends", "must be a file name", base, source=str(p))
    bp = (p.parent / base).resolve()
    if bp in _seen or bp == p.resolve():
        raise ConfigError("extends", "files extend each other in a cycle", base, source=str(p))
    if not bp.exists():
        raise ConfigError("extends", "no such file", str(bp), source=str(p))
    return _merge(read_layered(bp, (*_seen, p.resolve())), data)


def load_toml(cls: type[T], file: str | Path) -> T:
    """Load and validate a TOML file (with its ``extends`` chain) into ``cls``; every error names the file."""
    p = Path(file)
    data = read_layered(p)
    try:
        return build(cls, data)
    except ConfigError as exc:
        raise exc.with_source(str(p)) from None


def to_dict(obj: Any) -> Any:
    """Plain-dict form of a config dataclass (tuples become lists), for messages and JSON."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def override(obj: T, dotted: str, raw: str) -> T:
    """Return a copy of ``obj`` with ``dotted`` (e.g. ``control.rate_hz``) set from a CLI string.

    The string is parsed as a TOML value, so ``500``, ``0.5``, ``true``, ``[1, 2]`` and ``"x"`` work.
    """
    return override_many(obj, [(dotted, raw)])


def override_many(obj: T, items: list[tuple[str, str]]) -> T:
    """:func:`override` for several fields at once, validated together (so values that must agree, such as a
    policy and its priority, can change in one go)."""
    data = to_dict(obj)
    for dotted, raw in items:
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        cur = data
        parts = dotted.split(".")
        for part in parts[:-1]:
            if not isinstance(cur, dict) or part not in cur:
                raise ConfigError(dotted, "no such config field", raw, source="cli")
            cur = cur[part]
        if not isinstance(cur, dict) or parts[-1] not in cur:
            raise ConfigError(dotted, "no such config field", raw, source="cli")
        cur[parts[-1]] = value
    try:
        return build(type(obj), data)
    except ConfigError as exc:
        raise exc.with_source("cli") from None

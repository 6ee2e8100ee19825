"""Dotted, type-checked overrides of frozen dataclass configs, and cartesian sweeps.

There is one way to change a config from the outside: a dotted key and a value,
`train.lr=1e-4`, checked against the type annotation of the field it names. The command line
(`--set`, `--sweep`), the named arms and the size presets all go through `apply_overrides`, so a
typo or a wrong type is caught the same way wherever it comes from.
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import types
import typing
from typing import Any, Iterable, Iterator, Literal, Mapping, Sequence


class ConfigError(ValueError):
    """A bad config key or value; the message names the key, the value and the expected form."""


def require(config: Any, field: str, ok: bool, allowed: str) -> None:
    """A config section's own check of one field (called from `__post_init__`): raises a
    ValueError naming the section, the field, its value and what is allowed, which
    `apply_overrides` turns into a ConfigError naming the dotted key that set it."""
    if not ok:
        raise ValueError(f"{type(config).__name__}.{field}={getattr(config, field)!r}: expected {allowed}")


def did_you_mean(name: str, candidates: Iterable[str]) -> str:
    """"; did you mean 'x'?" for the known name closest to a mistyped one, "" when none is close.
    Every lookup by name (registries, config keys, tasks, model sizes) answers a typo with it."""
    match = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.5)
    return f"; did you mean '{match[0]}'?" if match else ""


def _closest(name: str, candidates: Sequence[str]) -> str:
    return f"{did_you_mean(name, candidates)} (known: {', '.join(sorted(candidates))})"


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("true", "1", "yes", "on"):
        return True
    if lowered in ("false", "0", "no", "off"):
        return False
    raise ValueError(text)


def coerce(value: Any, tp: Any, key: str) -> Any:
    """Returns `value` as an instance of the annotation `tp`, parsing strings from the CLI.

    Raises ConfigError naming `key` when the value does not fit. Supported annotations: bool,
    int, float, str, Literal[...], X | None, tuple[X, ...], tuple[X, Y] and nested dataclasses
    (only as already-built instances).
    """
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    try:
        if origin in (typing.Union, types.UnionType):
            if value is None or (isinstance(value, str) and value.strip().lower() == "none"):
                if type(None) in args:
                    return None
            errors = []
            for option in args:
                if option is type(None):
                    continue
                try:
                    return coerce(value, option, key)
                except ConfigError as err:
                    errors.append(str(err))
            raise ConfigError("; ".join(errors))
        if origin is Literal:
            for option in args:
                candidate = value
                if isinstance(value, str) and not isinstance(option, str):
                    candidate = coerce(value, type(option), key)
                if candidate == option and type(candidate) is type(option):
                    return option
            raise ValueError(value)
        if origin is tuple:
            items = value
            if isinstance(value, str):
                text = value.strip()
                opened, closed = text.startswith(("(", "[")), text.endswith((")", "]"))
                if (opened or closed) and (text[:1] + text[-1:]) not in ("()", "[]"):
                    raise ValueError(value)  # an unbalanced bracket
                items = [part for part in text.strip("()[] ").split(",") if part.strip()]
            if not isinstance(items, (list, tuple)):
                raise ValueError(value)
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(coerce(item, args[0], key) for item in items)
            if len(items) != len(args):
                raise ValueError(value)
            return tuple(coerce(item, arg, key) for item, arg in zip(items, args))
        if tp is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str):
                return _parse_bool(value)
            raise ValueError(value)
        if tp is int:
            if isinstance(value, bool):
                raise ValueError(value)
            if isinstance(value, int):
                return value
            if isinstance(value, str):
                return int(value.strip())
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ValueError(value)
        if tp is float:
            if isinstance(value, bool):
                raise ValueError(value)
            if isinstance(value, (int, float)):
                return float(value)
            if isinstance(value, str):
                return float(value.strip())
            raise ValueError(value)
        if tp is str:
            if isinstance(value, str):
                return value
            raise ValueError(value)
        if dataclasses.is_dataclass(tp):
            if isinstance(value, tp):
                return value
            raise ValueError(value)
    except ConfigError as err:
        raise ConfigError(
            f"config key '{key}': {value!r} is not a valid {_type_name(tp)} ({err})"
        ) from None
    except (TypeError, ValueError):
        raise ConfigError(
            f"config key '{key}': {value!r} is not a valid {_type_name(tp)}"
        ) from None
    raise ConfigError(f"config key '{key}': fields of type {_type_name(tp)} cannot be overridden")


def _set_path(config: Any, path: Sequence[str], value: Any, full_key: str) -> Any:
    if not dataclasses.is_dataclass(config):
        parent = ".".join(full_key.split(".")[: -len(path)])
        raise ConfigError(
            f"config key '{full_key}': '{parent}' is a {type(config).__name__}, not a config section"
        )
    fields = {f.name: f for f in dataclasses.fields(config)}
    head = path[0]
    if head not in fields:
        prefix = full_key[: len(full_key) - len(".".join(path))]
        raise ConfigError(
            f"unknown config key '{full_key}': {type(config).__name__} has no field '{head}'"
            + _closest(prefix + head, [prefix + name for name in fields])
        )
    if len(path) == 1:
        hints = typing.get_type_hints(type(config))
        new_value = coerce(value, hints[head], full_key)
    else:
        new_value = _set_path(getattr(config, head), path[1:], value, full_key)
    try:
        return dataclasses.replace(config, **{head: new_value})
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:  # the section's own checks (`require`, `__post_init__`)
        raise ConfigError(f"config key '{full_key}': {value!r} is not allowed ({err})") from None


def apply_overrides(config: Any, overrides: Mapping[str, Any]) -> Any:
    """Returns a copy of the frozen dataclass `config` with each dotted key set to its value."""
    for key, value in overrides.items():
        if not key or any(not part for part in key.split(".")):
            raise ConfigError(f"config key '{key}' is not a dotted field path like 'train.lr'")
        config = _set_path(config, key.split("."), value, key)
    return config


def get_path(config: Any, key: str) -> Any:
    """The value at a dotted key (raises ConfigError like `apply_overrides` on a bad key)."""
    value = config
    for part in key.split("."):
        if not dataclasses.is_dataclass(value) or part not in {f.name for f in dataclasses.fields(value)}:
            names = [f.name for f in dataclasses.fields(value)] if dataclasses.is_dataclass(value) else []
            raise ConfigError(f"unknown config key '{key}'" + _closest(part, names))
        value = getattr(value, part)
    return value


def parse_assignments(items: Sequence[str]) -> dict[str, str]:
    """`["train.lr=1e-4", "model.film=true"]` -> `{"train.lr": "1e-4", "model.film": "true"}`."""
    parsed: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override '{item}' is not of the form key.path=value")
        if key.strip() in parsed:
            raise ConfigError(f"config key '{key.strip()}' is given twice ({parsed[key.strip()]!r} and "
                              f"{value.strip()!r}); give each key once")
        parsed[key.strip()] = value.strip()
    return parsed


def expand_sweep(items: Sequence[str]) -> list[dict[str, str]]:
    """`["a.b=1,2", "c=x,y"]` -> the cartesian product: four override dicts, `a.b` varying slowest.

    A value that itself contains commas (a tuple) can be written in brackets: `m.s=[1,2],[3,4]`.
    """
    axes: list[tuple[str, list[str]]] = []
    for key, values in parse_assignments(items).items():
        choices = _split_sweep_values(key, values)
        if not choices:
            raise ConfigError(f"sweep '{key}' has no values; write {key}=v1,v2,...")
        axes.append((key, choices))
    return [dict(zip([k for k, _ in axes], point)) for point in itertools.product(*[v for _, v in axes])]


def _split_sweep_values(key: str, text: str) -> list[str]:
    values, depth, current = [], 0, ""
    for char in text:
        if char in "([":
            depth += 1
        elif char in ")]":
            depth -= 1
            if depth < 0:
                break
        if char == "," and depth == 0:
            values.append(current.strip())
            current = ""
        else:
            current += char
    if depth:
        raise ConfigError(f"sweep '{key}': unbalanced brackets in {text!r}; write a tuple value as "
                          f"{key}=[a,b],[c,d]")
    if current.strip():
        values.append(current.strip())
    return values


def to_dict(config: Any) -> Any:
    """A JSON-ready nested dict of a dataclass config (tuples become lists)."""
    if dataclasses.is_dataclass(config):
        return {f.name: to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, (tuple, list)):
        return [to_dict(item) for item in config]
    return config


def from_dict(cls: Any, data: Mapping[str, Any], where: str = "config") -> Any:
    """Rebuilds a dataclass config from `to_dict` output, type-checking every field."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        key = sorted(unknown)[0]
        raise ConfigError(f"{where}: unknown field '{key}'" + _closest(key, list(names)))
    required = [f.name for f in dataclasses.fields(cls) if f.name not in data
                and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if required:
        raise ConfigError(f"{where}: field '{required[0]}' missing (required fields: {required}; a config "
                          f"written by older code may predate them)")
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
            kwargs[name] = from_dict(tp, value, f"{where}.{name}")
        else:
            kwargs[name] = coerce(value, tp, f"{where}.{name}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from None


def cli_value(value: Any) -> str:
    """A value as `--set` reads it back: `coerce(cli_value(v), type, key) == v` for every
    supported annotation (tuples comma-separated in brackets, None as `none`, bools lower-case)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (tuple, list)):
        return "[" + ",".join(cli_value(item) for item in value) + "]"
    return str(value)


def describe_keys(config: Any, prefix: str = "") -> Iterator[tuple[str, str, Any]]:
    """Every dotted leaf key of a config as (key, type name, current value): what `--set` accepts."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            yield from describe_keys(value, prefix + f.name + ".")
        else:
            tp = hints[f.name]
            # generics in full (`tuple[str, ...]`, `Literal['l1', 'l2']`), plain classes by name
            name = _type_name(tp) if typing.get_origin(tp) is None else str(tp).replace("typing.", "")
            yield prefix + f.name, name, value


def key_table(config: Any) -> str:
    """`describe_keys` as a table grouped by section: one `key  type  value` line per key, values
    written as `--set` takes them."""
    rows = list(describe_keys(config))
    width = max(len(key) for key, _, _ in rows)
    type_width = max(len(tp) for _, tp, _ in rows)
    lines, section = [], None
    for key, tp, value in rows:
        here = key.split(".")[0] if "." in key else "run"
        if here != section:
            section = here
            lines.append(f"[{section}]")
        lines.append(f"  {key:{width}s}  {tp:{type_width}s}  {cli_value(value)}")
    return "\n".join(lines)

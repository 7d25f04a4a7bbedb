"""Typed configuration: nested frozen dataclasses with their defaults, overridden from TOML.

A TOML file mirrors the dataclass tree (``[world]``, ``[camera]``, ...); unknown keys and
wrongly typed values fail with the file, the dotted field and what was expected.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from core.errors import ConfigError


class SpecError(ConfigError, ValueError):
    """A spec file is malformed: the message says which file, which field and what was expected."""

    def __init__(self, path: Path | str, field: str, expected: str, got: Any = None):
        self.path, self.field, self.expected = str(path), field, expected
        detail = "" if got is None else f", got {got!r}"
        super().__init__(f"{path}: field '{field}': expected {expected}{detail}")


def load_toml(path: Path | str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise SpecError(path, "<file>", "an existing TOML file")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(path, "<file>", f"valid TOML ({e})") from None
    except UnicodeDecodeError as e:
        raise SpecError(path, "<file>", f"UTF-8 text ({e.reason} at byte {e.start})") from None


def _coerce(path: Path, field: str, hint, value):
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise SpecError(path, field, f"a table [{field}]", value)
        return override(hint(), value, path, field + ".")
    if hint is bool:
        if not isinstance(value, bool):
            raise SpecError(path, field, "true or false", value)
        return value
    if hint in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (hint is int and not isinstance(value, int)):
            raise SpecError(path, field, f"a{'n integer' if hint is int else ' number'}", value)
        return hint(value)
    if hint is str:
        if not isinstance(value, str):
            raise SpecError(path, field, "a string", value)
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise SpecError(path, field, "an array", value)
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            items = (args[0],) * len(value)
        else:
            if len(value) != len(args):
                raise SpecError(path, field, f"an array of {len(args)} values", value)
            items = args
        return tuple(_coerce(path, f"{field}[{i}]", item, v) for i, (item, v) in enumerate(zip(items, value)))
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return _coerce(path, field, options[0], value)
    return value


def override(base, table: dict, path: Path, prefix: str = ""):
    """A copy of dataclass ``base`` with the TOML table's values applied."""
    hints = typing.get_type_hints(type(base))
    names = {f.name for f in dataclasses.fields(base)}
    changes = {}
    for key, value in table.items():
        if key not in names:
            raise SpecError(path, prefix + key, f"a known field ({', '.join(sorted(names))})", key)
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise SpecError(path, prefix + key, f"a table [{prefix}{key}]", value)
            changes[key] = override(current, value, path, prefix + key + ".")
        else:
            changes[key] = _coerce(path, prefix + key, hints[key], value)
    try:
        return dataclasses.replace(base, **changes)
    except ValueError as e:  # a dataclass's own consistency check
        raise SpecError(path, prefix.rstrip(".") or "<file>", str(e)) from None


def load_config(cls, path: Path | str | None):
    """Defaults of ``cls``, overridden by the TOML file if one is given. A file may start from
    another: ``extends = "base.toml"`` (relative to the file) applies that one first."""
    if path is None:
        return cls()
    path = Path(path)
    return override(cls(), _table(path), path)


def _table(path: Path, chain: tuple[Path, ...] = ()) -> dict:
    table = load_toml(path)
    base = table.pop("extends", None)
    if base is None:
        return table
    if not isinstance(base, str):
        raise SpecError(path, "extends", "the path of a TOML file (relative to this one)", base)
    parent = (path.parent / base).resolve()
    if parent in chain or parent == path.resolve():
        raise SpecError(path, "extends", "a file that does not extend this one again", base)
    if not parent.is_file():
        raise SpecError(path, "extends", f"an existing file ({parent} is not)", base)
    return _merged(_table(parent, chain + (path.resolve(),)), table)


def _merged(base: dict, top: dict) -> dict:
    """``top`` over ``base``; tables merge key by key, anything else is replaced."""
    out = dict(base)
    for key, value in top.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def as_dict(config) -> dict:
    """JSON-ready form of a config, recorded next to every result."""
    return dataclasses.asdict(config)


def differing_fields(recorded: dict, config) -> list[str]:
    """Dotted names of the fields where a recorded config (``as_dict``, through JSON) differs from
    ``config``. A field the record lacks counts as recorded at its default: it was added after the
    record was written, with the behaviour before it as its default; a field unknown here differs."""
    return _differing(recorded, _as_json(config), _as_json(type(config)()), "")


def _as_json(config) -> dict:
    return json.loads(json.dumps(as_dict(config)))  # tuples become lists, as in a record


def _differing(recorded: dict, ours: dict, defaults: dict, prefix: str) -> list[str]:
    out = []
    for key in sorted(ours.keys() | recorded.keys()):
        name = prefix + key
        if key not in ours:
            out.append(name)
        elif key not in recorded:
            out += [name] if ours[key] != defaults[key] else []
        elif isinstance(ours[key], dict) and isinstance(recorded[key], dict):
            out += _differing(recorded[key], ours[key], defaults[key], name + ".")
        elif ours[key] != recorded[key]:
            out.append(name)
    return out


def toml_text(table: dict, header: str = "") -> str:
    """A config's dict form (``as_dict``, or a JSON record of it) as a TOML file that
    ``load_config`` reads back to the same values: scalars first, then one ``[table]`` per nested
    dict. TOML has no null, so a field whose value is None is left out (it loads at its default).
    ``header``: comment lines to put first."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    _toml_table(table, (), lines)
    return "\n".join(lines).strip("\n") + "\n"


def _toml_table(table: dict, name: tuple[str, ...], lines: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and v is not None}
    if name and (scalars or not any(isinstance(v, dict) for v in table.values())):
        lines += ["", "[" + ".".join(name) + "]"]
    lines += [f"{key} = {_toml_value(value)}" for key, value in scalars.items()]
    for key, value in table.items():
        if isinstance(value, dict):
            _toml_table(value, (*name, key), lines)


def _toml_value(value) -> str:
    if isinstance(value, enum.Enum):
        value = value.value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(int(value))
    if isinstance(value, float):
        return repr(float(value)) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                                  "inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, (list, tuple)):
        if any(v is None for v in value):
            raise ConfigError(f"toml_text: an array holds None, which TOML cannot write: {value!r}")
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"toml_text: no TOML form for {type(value).__name__} {value!r}")

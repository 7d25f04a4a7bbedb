"""Reading user TOML spec files with errors that name the file, the field and what was expected."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from core.config import SpecError


class Fields:
    """Typed access to one TOML table; every failure raises a SpecError naming the field."""

    def __init__(self, path: Path | str, table: dict, prefix: str = ""):
        self.path, self.table, self.prefix = path, table, prefix

    def _name(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def require(self, key: str) -> Any:
        if key not in self.table:
            raise SpecError(self.path, self._name(key), "a value (the field is missing)")
        return self.table[key]

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        value = self.table.get(key, default) if default is not None else self.require(key)
        if not isinstance(value, str) or (choices and value not in choices):
            expected = f"one of {', '.join(choices)}" if choices else "a string"
            raise SpecError(self.path, self._name(key), expected, value)
        return value

    def number(self, key: str, default: float | None = None, minimum: float | None = None,
               exclusive_minimum: bool = True) -> float:
        value = self.table.get(key, default) if default is not None else self.require(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SpecError(self.path, self._name(key), "a number", value)
        if minimum is not None and (value <= minimum if exclusive_minimum else value < minimum):
            bound = ">" if exclusive_minimum else ">="
            raise SpecError(self.path, self._name(key), f"a number {bound} {minimum}", value)
        return float(value)

    def vector(self, key: str, length: int, default: tuple | None = None) -> tuple[float, ...]:
        value = self.table.get(key, default) if default is not None else self.require(key)
        if (
            not isinstance(value, (list, tuple))
            or len(value) != length
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        ):
            raise SpecError(self.path, self._name(key), f"a list of {length} numbers", value)
        return tuple(float(v) for v in value)

    def tables(self, key: str) -> list["Fields"]:
        value = self.require(key)
        if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
            raise SpecError(self.path, self._name(key), "a non-empty array of tables ([[...]])", value)
        return [Fields(self.path, v, f"{self._name(key)}[{i}].") for i, v in enumerate(value)]

    def reject_unknown(self, known: set[str]) -> None:
        for key in self.table:
            if key not in known:
                raise SpecError(self.path, self._name(key), f"a known field ({', '.join(sorted(known))})", key)

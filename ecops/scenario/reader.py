"""The scenario reader: every check goes through one `Reader`, so every error names the
source, the dotted key and the value (`ScenarioError`, one line)."""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, Final, NoReturn

from ecops.limits import (
    INT64,
    SCENARIO_RANGES,
    target_speed_problem,
)
from ecops.toml_input import TomlInputError


class _Missing:
    def __repr__(self) -> str:
        return "<missing>"


MISSING: Final = _Missing()
"""`ScenarioError.value` when the key is absent."""


class ScenarioError(ValueError):
    """A scenario that cannot be used. `str()` is one line: `source: key = value: problem`."""

    def __init__(self, source: str, key: str, value: object, problem: str) -> None:
        self.source = source
        self.key = key
        self.value = value
        self.problem = problem
        super().__init__(self._line())

    def _line(self) -> str:
        source, key, problem = (printable(s) for s in (self.source, self.key, self.problem))
        if not key:
            return f"{source}: {problem}"
        return f"{source}: {key} = {short_repr(self.value)}: {problem}"

    def __str__(self) -> str:
        return self._line()

    def __reduce__(self) -> tuple[type[ScenarioError], tuple[str, str, object, str]]:
        return (type(self), (self.source, self.key, self.value, self.problem))


def printable(text: str) -> str:
    """`text` with control characters escaped, so a hostile key cannot split the error line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def short_repr(value: object, limit: int = 80) -> str:
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # an int of > 4300 digits, a too deeply nested list
        return f"<{type_name(value)}>"
    text = " ".join(text.split())  # one line, whatever the value holds
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------------------------


def join_key(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


class Reader:
    def __init__(self, source: str) -> None:
        self.source = source
        self.vehicle_ids: set[str] = set()

    def fail(self, key: str, value: object, problem: str) -> NoReturn:
        raise ScenarioError(self.source, key, value, problem)

    def table(self, value: object, key: str) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            self.fail(key, value, f"expected a table, got {type_name(value)}")
        return value

    def keys(self, table: Mapping[str, Any], path: str, allowed: Sequence[str]) -> None:
        for k in table:
            if k not in allowed:
                close = difflib.get_close_matches(k, allowed, n=1, cutoff=0.6)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                where = f"in [{path}]" if path else "at the top level"
                self.fail(join_key(path, k), table[k], f"unknown key {where}{hint}")

    def get(self, table: Mapping[str, Any], path: str, key: str) -> object:
        if key not in table:
            self.fail(join_key(path, key), MISSING, "required key is missing")
        return table[key]

    def number(self, value: object, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, value, f"expected a number, got {type_name(value)}")
        if isinstance(value, int) and not INT64[0] <= value <= INT64[1]:
            self.fail(key, value, "integer outside TOML's 64-bit range")
        x = float(value)
        if not math.isfinite(x):
            self.fail(key, value, "must be a finite number")
        return x

    def bounded(self, value: object, key: str, rule: str) -> float:
        """A number within `SCENARIO_RANGES[rule]` (docs/scenario-format.md, Bounds)."""
        x = self.number(value, key)
        problem = SCENARIO_RANGES[rule].problem(x)
        if problem:
            self.fail(key, value, problem)
        return x

    def positive(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if x <= 0.0:
            self.fail(key, value, "must be > 0")
        return x

    def nonneg(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if x < 0.0:
            self.fail(key, value, "must be >= 0")
        return x

    def string(self, value: object, key: str) -> str:
        if not isinstance(value, str):
            self.fail(key, value, f"expected a string, got {type_name(value)}")
        return value

    def ident(self, value: object, key: str) -> str:
        # Ids end up in zenoh key expressions, systemd instance names and file names.
        s = self.string(value, key)
        if not s:
            self.fail(key, value, "must not be empty")
        if not IDENT.fullmatch(s):
            self.fail(key, value, "ids are 1-64 letters, digits, '_', '-' or '.', "
                      "starting with a letter or digit")
        return s

    def array(self, value: object, key: str, min_len: int = 0) -> list[object]:
        if not isinstance(value, list):
            self.fail(key, value, f"expected an array, got {type_name(value)}")
        items: list[object] = value
        if len(items) < min_len:
            noun = "entry" if min_len == 1 else "entries"
            self.fail(key, value, f"needs at least {min_len} {noun}, has {len(items)}")
        return items

    def lat(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if not -90.0 <= x <= 90.0:
            self.fail(key, value, "latitude must be within [-90, 90] degrees")
        return x

    def lon(self, value: object, key: str) -> float:
        x = self.number(value, key)
        if not -180.0 <= x <= 180.0:
            self.fail(key, value, "longitude must be within [-180, 180] degrees")
        return x

    def vec2(self, value: object, key: str) -> tuple[float, float]:
        items = self.array(value, key)
        if len(items) != 2:
            self.fail(key, value, f"expected 2 numbers, got {len(items)} entries")
        return (self.number(items[0], f"{key}[0]"), self.number(items[1], f"{key}[1]"))

    def velocity(self, value: object, key: str) -> tuple[float, float]:
        """A target velocity [north, east], m/s, no faster than the market takes."""
        v = self.vec2(value, key)
        problem = target_speed_problem(v)
        if problem:
            self.fail(key, value, problem)
        return v

    def known_vehicle(self, vid: str, key: str) -> None:
        if vid not in self.vehicle_ids:
            close = difflib.get_close_matches(vid, sorted(self.vehicle_ids), n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            self.fail(key, vid, f"no vehicle has this id{hint}")


def type_name(value: object) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, Mapping):
        return "a table"
    return type(value).__name__


IDENT: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def scenario_error(source: str, exc: TomlInputError) -> ScenarioError:
    if exc.value is None:  # the text as a whole, or nesting too deep to show as a value
        return ScenarioError(source, "", MISSING, str(exc))
    return ScenarioError(source, exc.key, exc.value, exc.problem)


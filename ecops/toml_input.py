"""TOML text from outside (scenario files, daemon configs, mission puts) -> a bounded document.

`tomllib` alone lets some inputs escape as exceptions other than `TOMLDecodeError`: nesting of
a few thousand arrays or inline tables (`RecursionError`), an integer of more than 4300 digits
(`ValueError` from `int()`), and it accepts integers TOML does not have (beyond 64 bits, which
later overflow `float()`). `loads` turns every one of them, and text over a size limit, into
one `TomlInputError` naming the key, and returns only documents nested at most `MAX_NESTING`
deep whose integers are TOML's. Pure: the caller reads the file.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from typing import Any

from ecops.limits import INT64, MAX_NESTING

__all__ = ["TomlInputError", "check_document", "loads"]


class TomlInputError(ValueError):
    """Why a TOML text or document is refused. `key` is the dotted path ("" for the text as a
    whole), `value` the offending value (None when there is none to show)."""

    def __init__(self, key: str, value: object, problem: str) -> None:
        self.key = key
        self.value = value
        self.problem = problem
        super().__init__(f"{key}: {problem}" if key else problem)


def loads(text: str, *, max_chars: int) -> dict[str, Any]:
    """Decode `text` (at most `max_chars` characters and as many UTF-8 bytes) or raise
    `TomlInputError`."""
    if len(text) > max_chars or len(text.encode("utf-8", "surrogatepass")) > max_chars:
        raise TomlInputError("", None, f"larger than {_size(max_chars)}; refusing to read it")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TomlInputError("", None, f"not valid TOML: {exc}") from None
    except RecursionError:
        raise TomlInputError("", None, f"arrays or tables nested more than {MAX_NESTING} "
                             "deep") from None
    except ValueError:  # int() of a literal of more than 4300 digits (sys.int_info)
        raise TomlInputError("", None, "not valid TOML: an integer with thousands of digits "
                             "(TOML integers are 64-bit)") from None
    check_document(doc)
    return doc


def check_document(doc: Mapping[str, Any]) -> None:
    """Refuse nesting deeper than `MAX_NESTING` and integers outside 64 bits, naming the first
    such key in document order. Iterative: a hostile document cannot exhaust the stack."""
    stack: list[tuple[object, tuple[str | int, ...]]] = [(doc, ())]
    while stack:
        node, path = stack.pop()
        if isinstance(node, Mapping | list):
            if len(path) > MAX_NESTING:
                raise TomlInputError(_path(path), None,
                                     f"arrays or tables nested more than {MAX_NESTING} deep")
            items = list(node.items()) if isinstance(node, Mapping) else list(enumerate(node))
            stack.extend((v, (*path, k)) for k, v in reversed(items))
        elif isinstance(node, int) and not isinstance(node, bool) and not (
                INT64[0] <= node <= INT64[1]):
            raise TomlInputError(_path(path), node, "integer outside TOML's 64-bit range")


def _path(steps: tuple[str | int, ...], limit: int = 8) -> str:
    """`a.b[0].c`, the way the scenario and config errors name keys; the middle of a very
    deep path is left out."""
    if len(steps) > limit:
        steps = (*steps[: limit // 2], "...", *steps[-limit // 2:])
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else str(s))
    return out


def _size(n: int) -> str:
    return f"{n // (1 << 20)} MiB" if n % (1 << 20) == 0 else f"{n} bytes"

"""argparse as every command of the project uses it: one-line errors, exit status 2.

Shared by `groundstation`, `ecops-sitl` and `ecops-companion` (standard library only, so the
daemon and the SITL take nothing else of the ground station with it).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, NoReturn

EXIT_USAGE = 2  # bad input: the same status for every command


def one_line(message: str) -> str:
    """`message` with control characters escaped: a newline in a file name or a value the
    user typed must not split the one-line error (scripts read the first line)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in message)


def write_error(prog: str, message: str) -> None:
    """The one line a command writes to stderr before it exits non-zero."""
    sys.stderr.write(f"{prog}: {one_line(message)}\n")


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit status 2."""

    def error(self, message: str) -> NoReturn:
        write_error(self.prog, f"error: {message}")
        sys.exit(EXIT_USAGE)

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # Python 3.11's argparse drops a value of "--" (`--timeout=--`) as if it were the
        # end-of-options marker and hands the option an empty list, unconverted and unchecked.
        if action.option_strings and action.nargs is None and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected a value, "
                       "got '--'")
        return super()._get_values(action, arg_strings)

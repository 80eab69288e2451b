"""argparse as every command of the project uses it: one-line errors, exit status 2.

Shared by `groundstation`, `ecops-sitl` and `ecops-companion` (standard library only, so the
daemon and the SITL take nothing else of the ground station with it).
"""

from __future__ import annotations

import argparse
import re
import sys
from typing import Any, NoReturn

EXIT_USAGE = 2  # bad input: the same status for every command

# A command-line word that starts like a negative number is a value, never an option: the
# southern and western hemispheres type `--home -35.36,149.16,584,0`, `--lat -35.1`,
# `--lon -1e-3`. Python 3.11's argparse knows only plain negative numbers (`-35`, `-35.1`) and
# takes any other word after a dash for an unknown option ("expected one argument"); this is
# the rule Python 3.13 adopted. No option of ours is spelled like a number, so none is shadowed.
NEGATIVE_NUMBER_RE = re.compile(r"^-\.?\d")


def one_line(message: str) -> str:
    """`message` with control characters escaped: a newline in a file name or a value the
    user typed must not split the one-line error (scripts read the first line)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in message)


def write_error(prog: str, message: str) -> None:
    """The one line a command writes to stderr before it exits non-zero."""
    sys.stderr.write(f"{prog}: {one_line(message)}\n")


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump) and exit status 2; a word that starts
    like a negative number (`-35.36,149.16`) is a value (NEGATIVE_NUMBER_RE)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBER_RE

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

"""Reading the files an operator hands a command: scenarios, daemon configs, run records.

Opening a FIFO blocks until someone writes to it (forever, for a scenario given by mistake),
`/dev/zero` reads until memory runs out, and a directory fails somewhere deep in a library.
`read_input_file` opens without blocking, refuses anything but a regular file and anything
larger than its limit before reading, and never reads more than the limit (a file that grows
meanwhile is refused, not followed). Problems are `InputFileError`, an `OSError` with a
`strerror` fit for a one-line message. `read_scenario` is the one way every tool (the ground
station, `ecops-sitl fly`, the companion's `[vehicle] scenario`) reads a scenario file.

Standard library plus `ecops` only, so the ground station and the SITL can share it.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ecops.mission import Mission

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


class InputFileError(OSError):
    """A file that is not read: not a regular file, too large, or the OS said no."""


def regular_file_problem(path: str | os.PathLike[str]) -> str | None:
    """Why `path` is not a regular file one may open for reading (None: it is one). For files
    a library opens itself (tlogs): check this first, so a FIFO cannot hang it."""
    try:
        st = os.stat(path)
    except OSError as exc:
        return exc.strerror or str(exc)
    return _kind_problem(st.st_mode)


def _kind_problem(mode: int) -> str | None:
    if stat.S_ISREG(mode):
        return None
    kind = next((name for test, name in _KINDS if test(mode)), None)
    return f"not a regular file ({kind})" if kind else "not a regular file"


def read_input_file(path: str | os.PathLike[str], *, limit: int,
                    follow_links: bool = True) -> bytes:
    """The whole content of regular file `path`, at most `limit` bytes, or `InputFileError`
    (errno ENOENT when it does not exist). `follow_links=False` refuses a symbolic link."""
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC
    try:
        fd = os.open(path, flags if follow_links else flags | os.O_NOFOLLOW)
    except OSError as exc:
        if exc.errno == errno.ELOOP and not follow_links:
            raise InputFileError(exc.errno, "a symbolic link, not a regular file",
                                 str(path)) from None
        raise InputFileError(exc.errno, exc.strerror or str(exc), str(path)) from None
    try:
        st = os.fstat(fd)
        problem = _kind_problem(st.st_mode)
        if problem:
            raise InputFileError(errno.EINVAL, problem, str(path))
        if st.st_size > limit:
            raise InputFileError(errno.EFBIG, f"{st.st_size} bytes, more than the {limit} "
                                 "this file may have", str(path))
        chunks: list[bytes] = []
        size = 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 16, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise InputFileError(errno.EFBIG, f"grew past the {limit} bytes this file may "
                                 "have while it was read", str(path))
        return b"".join(chunks)
    except InputFileError:
        raise
    except OSError as exc:
        raise InputFileError(exc.errno, exc.strerror or str(exc), str(path)) from None
    finally:
        os.close(fd)


def read_scenario(path: str | os.PathLike[str]) -> tuple[Mission, str]:
    """Read and parse a scenario file: the mission and its text (decoded, without a BOM).

    Every problem, reading or parsing, is one `ScenarioError` naming the file."""
    from ecops.limits import MAX_SCENARIO_BYTES
    from ecops.scenario import MISSING, ScenarioError, parse_scenario

    source = str(path)
    try:
        raw = read_input_file(Path(path), limit=MAX_SCENARIO_BYTES)
    except InputFileError as exc:
        raise ScenarioError(source, "", MISSING, f"cannot read: {exc.strerror}") from None
    mission = parse_scenario(raw, source)
    return mission, raw.decode("utf-8-sig")

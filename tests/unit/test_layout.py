"""Architecture guard: `ecops` stays pure (no I/O, no wall clock, no global randomness)."""

from __future__ import annotations

import ast
from pathlib import Path

ECOPS = Path(__file__).resolve().parents[2] / "ecops"

FORBIDDEN_MODULES = {
    "asyncio", "socket", "selectors", "subprocess", "threading", "multiprocessing",
    "time", "datetime", "random", "zenoh", "mavsdk", "pymavlink", "jsbsim",
    "companion", "groundstation", "sitl", "matplotlib", "rich", "logging.handlers",
}
FORBIDDEN_CALLS = {"open", "print", "input"}
FORBIDDEN_NUMPY_GLOBALS = {"seed", "rand", "randn", "randint", "random", "choice", "shuffle"}


def _violations(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found: list[str] = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            if name in FORBIDDEN_MODULES or name.split(".")[0] in FORBIDDEN_MODULES:
                found.append(f"{path.name}:{node.lineno} imports {name}")
        if isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Name) and func.id in FORBIDDEN_CALLS:
                found.append(f"{path.name}:{node.lineno} calls {func.id}()")
            if (
                isinstance(func, ast.Attribute)
                and func.attr in FORBIDDEN_NUMPY_GLOBALS
                and isinstance(func.value, ast.Attribute)
                and func.value.attr == "random"
            ):
                found.append(f"{path.name}:{node.lineno} uses global numpy.random.{func.attr}")
    return found


def test_ecops_has_no_io_clock_or_global_randomness() -> None:
    files = sorted(ECOPS.rglob("*.py"))
    assert files, "ecops/ has no modules"
    problems = [v for f in files if "bench" not in f.parts for v in _violations(f)]
    assert not problems, "\n".join(problems)

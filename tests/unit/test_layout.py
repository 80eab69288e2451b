"""Architecture guards: `ecops` stays pure (no I/O, no wall clock, no global randomness), the
packages import each other one way only (ALLOWED, docs/architecture.md), and no module imports
itself back through others (no import cycle, lazy imports in functions included)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ECOPS = ROOT / "ecops"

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
    problems = [v for f in files for v in _violations(f)]
    assert not problems, "\n".join(problems)


# Which of our packages each package may import (besides itself). `shared` is the standard-library
# edge code (one-line argparse, input files); `testbed` is the rig around the aircraft and may use
# everything, and only tests and benchmarks use it.
OURS = ("ecops", "shared", "sitl", "companion", "groundstation", "testbed", "bench", "tests")
ALLOWED: dict[str, frozenset[str]] = {
    "ecops": frozenset(),
    "shared": frozenset({"ecops"}),
    "sitl": frozenset({"ecops", "shared"}),
    "companion": frozenset({"ecops", "shared"}),
    "groundstation": frozenset({"ecops", "shared", "companion"}),
    "testbed": frozenset({"ecops", "shared", "sitl", "companion", "groundstation"}),
    "bench": frozenset({"ecops", "shared", "sitl", "companion", "groundstation", "testbed"}),
}


@functools.cache
def _imports(path: Path) -> tuple[tuple[int, str], ...]:
    """Every absolute import in `path` (module level or inside a function), with its line;
    `from a import b` gives both `a` and `a.b` (b may be a module)."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return tuple(found)


def arrow_violations(root: Path) -> list[str]:
    """`file:line imports X` for each import of one of our packages its package may not use."""
    problems: list[str] = []
    for package, allowed in ALLOWED.items():
        for path in sorted((root / package).rglob("*.py")):
            for line, name in _imports(path):
                top = name.split(".")[0]
                if top in OURS and top != package and top not in allowed:
                    may = sorted(allowed) or "nothing of ours"
                    problems.append(f"{path.relative_to(root)}:{line} imports {name} "
                                    f"({package} may import {may})")
    return problems


def _module_name(root: Path, path: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_cycles(root: Path) -> list[list[str]]:
    """Groups of our modules that import each other round (strongly connected components of
    more than one module), a function-level import counted like a module-level one."""
    files = {_module_name(root, p): p for pk in ALLOWED for p in (root / pk).rglob("*.py")}
    graph = {m: sorted({n for _, n in _imports(p) if n in files and n != m})
             for m, p in files.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:  # Tarjan
        index[m] = low[m] = len(index)
        stack.append(m)
        for n in graph[m]:
            if n not in index:
                visit(n)
                low[m] = min(low[m], low[n])
            elif n in stack:
                low[m] = min(low[m], index[n])
        if low[m] == index[m]:
            group = []
            while True:
                n = stack.pop()
                group.append(n)
                if n == m:
                    break
            if len(group) > 1:
                cycles.append(sorted(group))

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return cycles


def test_packages_import_each_other_one_way() -> None:
    assert all((ROOT / p).is_dir() for p in ALLOWED), "a package of ALLOWED is missing"
    problems = arrow_violations(ROOT)
    assert not problems, "\n".join(problems)


def test_no_module_imports_itself_back() -> None:
    cycles = import_cycles(ROOT)
    assert not cycles, "\n".join(" <-> ".join(c) for c in cycles)


def test_the_guards_see_a_wrong_arrow_and_a_cycle(tmp_path: Path) -> None:
    """The two checks above fail on a tree that breaks them (a copy with two bad imports)."""
    for package in ALLOWED:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "sitl" / "fly.py").write_text("from testbed import demo\n")
    (tmp_path / "testbed" / "demo.py").write_text("def f() -> None:\n    import sitl.fly\n")
    (tmp_path / "companion" / "cli.py").write_text("from groundstation.argparsing import X\n")
    problems = arrow_violations(tmp_path)
    assert any(p.startswith("sitl/fly.py:1 imports testbed.demo") for p in problems), problems
    assert any(p.startswith("companion/cli.py:1 imports groundstation") for p in problems)
    assert import_cycles(tmp_path) == [["sitl.fly", "testbed.demo"]]

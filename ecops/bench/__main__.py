"""`python -m ecops.bench NAME [ARGS]`: run the benchmark module `ecops.bench.NAME`."""

from __future__ import annotations

import importlib
import pkgutil
import sys

import ecops.bench


def main(argv: list[str]) -> int:
    names = sorted(
        m.name for m in pkgutil.iter_modules(ecops.bench.__path__) if not m.name.startswith("_")
    )
    if not argv or argv[0] not in names:
        sys.stderr.write(f"usage: python -m ecops.bench {{{','.join(names)}}} [args]\n")
        return 2
    mod = importlib.import_module(f"ecops.bench.{argv[0]}")
    result: int = mod.main(argv[1:])
    return result


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

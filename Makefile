# The two commands a new user runs (README.md): `make demo` and `make test`.
# Both build .venv on first use and reuse it afterwards; nothing else is needed.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test check lint

# Reinstall when the dependency list changes.
$(STAMP): pyproject.toml
	@./.ci/debian-deps systemd iproute2 procps openssl
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m testbed.demo

# Lint and types over every package (what `make test` and `make check` both start with).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy --strict ecops/ shared/ companion/ groundstation/ sitl/ testbed/ bench/

# The whole suite, integration tests with real processes included: what CI runs.
test: lint
	$(BIN)/python -m pytest

# The inner loop: lint, types and the unit tests (no processes, no network), on every core,
# leaving out the `heavy` ones (quality bars, closed-loop properties: `make test` runs them).
check: lint
	$(BIN)/python -m pytest tests/unit -q -m "not heavy" -n auto

# The two commands a new user runs (README.md): `make demo` and `make test`.
# Both build .venv on first use and reuse it afterwards; nothing else is needed.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test

# Reinstall when the dependency list changes.
$(STAMP): pyproject.toml
	@./.ci/debian-deps systemd iproute2 procps openssl
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m sitl.demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy --strict ecops/
	$(BIN)/python -m pytest

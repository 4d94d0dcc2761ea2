# `make run` and `make test` do all the set-up on a fresh machine: they build .venv from
# pyproject.toml (registries only), then act.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test lint schema clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/errxfer demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: lint
	$(BIN)/pytest

schema: $(STAMP)
	$(BIN)/errxfer schema

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache

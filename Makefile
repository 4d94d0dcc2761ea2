# `make run` and `make test` do all the set-up on a fresh machine: they build .venv from
# pyproject.toml (registries only), then act. `run` installs what running needs (RUNTIME); the
# tests and linters (the dev extra) come with `make test` (STAMP).
PYTHON  ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
RUNTIME := $(VENV)/.runtime
STAMP   := $(VENV)/.installed

.PHONY: run test lint tools schema bench clean

$(RUNTIME): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(RUNTIME)

$(STAMP): $(RUNTIME)
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(RUNTIME)
	$(BIN)/errxfer demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# The compose-file test needs Debian's docker-compose (it validates without a Docker engine);
# the browser test (tests/integration/test_browser.py) Debian's chromium.
tools:
	@for tool in docker-compose chromium; do \
	  command -v $$tool >/dev/null 2>&1 || { \
	    if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$tool >/dev/null; \
	    else echo "install $$tool (Debian: apt-get install $$tool)"; exit 1; fi; }; \
	done

test: lint tools
	$(BIN)/pytest

schema: $(RUNTIME)
	$(BIN)/errxfer schema

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache

# Benchmarks print figures; they are not tests (a few minutes, on a quiet machine if possible).
bench: $(RUNTIME)
	$(BIN)/python -m bench.experiment
	$(BIN)/python -m bench.memory
	$(BIN)/python -m bench.pipeline
	$(BIN)/python -m bench.reliability

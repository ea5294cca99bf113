# r2se: every target sets up the virtual environment from the repo's own files first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup run test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --disable-pip-version-check -q -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

# The main job on the embedded default (until the pipeline exists: build the benchmark, show its stats).
run: $(STAMP)
	$(BIN)/r2se data build --preset default
	$(BIN)/r2se data stats

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_scorer.py
	$(BIN)/python benchmarks/bench_bulk.py
	$(BIN)/python benchmarks/bench_datagen.py
	$(BIN)/r2se data build --preset default --no-progress
	$(BIN)/python benchmarks/bench_score_cache.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis

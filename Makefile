# r2se: every target sets up the virtual environment from the repo's own files first.
PYTHON ?= python3
SHELL  := /bin/bash
.SHELLFLAGS := -o pipefail -c
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup run test bench clean

$(STAMP): pyproject.toml
	@echo "make: creating $(VENV) and installing r2se with its pinned dependencies (about 1-3 min; once)"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --disable-pip-version-check --progress-bar off -e ".[dev]" | { grep -E "^(Collecting|Successfully)" || true; }
	touch $(STAMP)
	@echo "make: $(VENV) is ready"

setup: $(STAMP)

# The main job: the whole R2SE pipeline on the embedded default preset (report in runs/default-s0/report).
run: $(STAMP)
	$(BIN)/r2se run --preset default

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_scorer.py
	$(BIN)/python benchmarks/bench_bulk.py
	$(BIN)/python benchmarks/bench_datagen.py
	$(BIN)/r2se data build --preset default --no-progress
	$(BIN)/python benchmarks/bench_score_cache.py
	$(BIN)/python benchmarks/bench_planner.py
	$(BIN)/python benchmarks/bench_ensemble.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis

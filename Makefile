# LENS farm: set-up commands for a fresh machine (see README.md).
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install weights demo test lint lock bench services browser prometheus clean

$(STAMP): pyproject.toml requirements/dev.txt
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; install Python 3.11" >&2; exit 1; }
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements/dev.txt
	$(BIN)/python -m pip install --quiet --no-deps -e .
	$(BIN)/python -m pip check
	touch $(STAMP)

install: $(STAMP) weights

## ImageNet weights for CoordiNet's backbone into $TORCH_HOME/hub/checkpoints (hash-checked; kept when present).
weights: $(STAMP)
	$(BIN)/python scripts/fetch_weights.py

## The main job on embedded defaults: local files, SQLite, no services.
demo: $(STAMP) weights
	$(BIN)/lens demo --out demo_output

## Start Redis and PostgreSQL if they are down, install Chromium and Prometheus if missing, fetch the ImageNet
## weights, then run the whole test suite.
test: $(STAMP) weights services browser prometheus
	$(BIN)/python -m pytest

services:
	@bash scripts/ensure_services.sh

## Debian's Chromium for the dashboard's browser test (tests/dashboard).
browser:
	@bash scripts/ensure_browser.sh

## Debian's Prometheus server for the monitoring test (tests/monitoring); the test runs the binary itself.
prometheus:
	@bash scripts/ensure_prometheus.sh

lint: $(STAMP)
	$(BIN)/ruff check .

## Rewrite requirements/*.txt from pyproject.toml's ranges (pip-compile), keeping locked versions; UPGRADE=1 upgrades.
lock: $(STAMP)
	bash scripts/lock.sh

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache demo_output

# seaservo: every target bootstraps .venv from pyproject.toml by itself.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
OUT ?= runs/demo

.PHONY: setup test lint format demo sim compare bench soak clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports --no-cache

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

test: lint
	$(VENV)/bin/pytest -q

demo: $(STAMP)
	$(VENV)/bin/seaservo demo --out $(OUT)

compare: $(STAMP)
	$(VENV)/bin/seaservo compare --out runs/compare

# the anchors need the optional 'bench' extra (do-mpc); without it their row is skipped
bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[dev,bench]' || echo "bench: the 'bench' extra (do-mpc) could not be installed: its anchor is skipped"
	$(PY) -m bench

# One hour of the distributed mission with the fault table scheduled through it (not in
# CI; tests/test_soak.py flies 3 minutes of it): SOAK_ARGS="--duration 1800 --faults none"
# is issue 16's 30-minute mission. Writes runs/soak/soak.json; exit 1 if a criterion fails.
SOAK_ARGS ?=
soak: $(STAMP)
	$(PY) -m seaservo.soak --out runs/soak $(SOAK_ARGS)

clean:
	rm -rf $(VENV) runs .mypy_cache .ruff_cache .pytest_cache

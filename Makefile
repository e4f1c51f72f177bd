# Two entry points, each idempotent on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO := out/demo

.PHONY: demo test lint setup clean

setup: $(VENV)/.installed

# Reinstall only when the dependency list changes.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -e '.[test]'
	touch $@

# The main job: DELTA with online learning on a sequence the project generates itself.
demo: setup
	$(PY) -m tools.synth $(DEMO)/data --frames 120 --objects 6 --seed 0
	$(PY) launch.py --seq $(DEMO)/data/SYNTH-01 --out $(DEMO)
	@echo "results: $(DEMO)/SYNTH-01.txt, metrics: $(DEMO)/SYNTH-01.metrics.json"

lint: setup
	$(VENV)/bin/ruff check .

test: lint
	$(PY) -m pytest -q

clean:
	rm -rf out .pytest_cache

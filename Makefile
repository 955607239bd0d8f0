# Two commands on a fresh clone: `make demo` and `make test`. Each bootstraps .venv if it is missing.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export RL_LOGGING_LEVEL ?= WARNING
export MUJOCO_GL ?= egl

.PHONY: demo test test-fast lint venv clean stress docs docs-check

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev,formats,robosuite,robotics,pusht,ray]" || { \
	  echo "*** robosuite did not install (its pynput dependency builds evdev with gcc): installing without it;" \
	       "tests/test_robosuite.py will be skipped ***"; \
	  $(PY) -m pip install -q -e ".[dev,formats,robotics,pusht,ray]"; }
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m recipes.demo

lint: $(STAMP)
	$(PY) -m ruff check postbc tests recipes benchmarks studies docs tools

test: lint
	$(PY) -m pytest

test-fast: lint  # the edit-test loop: everything but the tests marked `learning` (training runs, Ray, the docs build)
	$(PY) -m pytest -m "not slow and not learning"

docs: $(STAMP)  # the documentation site, offline, warnings as errors -> site/index.html
	$(PY) -m sphinx -W --keep-going -q -b html docs site

docs-check: docs  # screenshots of the built site in headless Chromium -> docs/screenshots/ (committed; not in `make test`)
	$(PY) docs/screenshots.py

stress: $(STAMP)  # kill -9 a tiny recipe run 20 times, inside each stage in turn, resuming each time and comparing with an unkilled run (4 min beside two long jobs; not in `make test`)
	$(PY) -m tools.kill_resume_stress --kills 20 --seed 0

clean:
	rm -rf $(VENV) runs .pytest_cache site

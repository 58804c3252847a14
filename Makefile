# hdforce: the two entry points are `make demo` and `make test`; each creates .venv when missing.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell sha1sum pyproject.toml | cut -c1-12)

# Rules of the house: discovery never leaves the machine unless the user says otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export PYTHONUNBUFFERED := 1

.PHONY: venv demo test lint bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip==24.3.1"
	$(PY) -m pip install --quiet -e ".[test]"
	@rm -f $(VENV)/.installed-*
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py

test: $(STAMP)
	$(PY) -m ruff check src sim_bridge tests scripts ros_ws
	$(PY) -m mypy
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q -ra -n 2 --dist loadgroup

bench: $(STAMP)
	$(PY) scripts/bench_physics.py

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info

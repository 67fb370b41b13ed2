# The two commands of the README: `make demo` (the simulated three-robot mission) and
# `make test` (the whole test suite). Both create the virtual environment on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/robotd sim --out runs/demo

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check robotd tests bench
	$(VENV)/bin/ruff format --check robotd tests bench
	$(VENV)/bin/mypy
	$(VENV)/bin/mypy bench

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast bench bench-scale lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,fast,mpi,deploy,control]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/khop run --out results/paper-consensus

test: $(STAMP)
	$(PY) -m pytest -q

# The edit-and-test loop: every test not marked slow (tests/conftest.py), on every core,
# in under a minute.  `make test` (and CI) runs the whole suite, one test at a time.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow" -n auto

bench: $(STAMP)
	$(PY) benchmarks/observer_step.py
	$(PY) benchmarks/implicit_step.py
	$(PY) benchmarks/cli_run.py

bench-scale: $(STAMP)
	$(PY) benchmarks/scale.py

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks

clean:
	rm -rf results build *.egg-info src/*.egg-info

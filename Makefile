PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench bench-scale lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,fast,mpi,deploy,control]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/khop run --out results/paper-consensus

test: $(STAMP)
	$(PY) -m pytest -q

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

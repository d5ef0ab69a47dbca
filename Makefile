# Two entry points (README): `make demo` runs the main job, `make test` runs the tests.
# `make docs` regenerates every figure of README.md and docs/ (docs/regenerate.py); `make bench` runs the benchmarks
# and writes their timings into docs/benchmarks.md.
# Each builds its own virtual environment in .venv from pyproject.toml on first use.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-stamp
export MAVLINK20 := 1

.PHONY: demo test bench docs clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/python -m examples.demo

# the tests in two phases (tests/conftest.py): the in-process ones and those whose outcome does not depend on the
# machine's speed on two workers, then the ones that run on the wall clock alone, one at a time; it fails if either
# phase does
test: $(STAMP)
	status=0; \
	$(VENV)/bin/python -m pytest -q --durations=15 -n 2 -m "not processes or load_tolerant" || status=$$?; \
	$(VENV)/bin/python -m pytest -q --durations=15 -m "processes and not load_tolerant" || status=$$?; \
	exit $$status

bench: $(STAMP)
	$(VENV)/bin/python -m bench.run_all --write-docs

docs: $(STAMP)
	$(VENV)/bin/python docs/regenerate.py

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis

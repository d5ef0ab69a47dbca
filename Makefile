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

# the tests in parts (tests/conftest.py): on two workers the in-process ones and the process tests whose outcome does
# not depend on the machine's speed (lockstep flights, Dask); then those on the wall clock one at a time, with the
# in-process logtools tests beside them at the lowest CPU priority (nice 19, one worker; marker beside); then, alone,
# the real-time ArduCopter flight (marker alone). It fails if any part does.
test: $(STAMP)
	@status=0; log=$$(mktemp); \
	$(VENV)/bin/python -m pytest -q --durations=15 -n 2 -m "(not processes and not beside) or load_tolerant" \
		|| status=$$?; \
	nice -n 19 $(VENV)/bin/python -m pytest -q --durations=15 -m beside >$$log 2>&1 & bg=$$!; \
	trap 'kill $$bg 2>/dev/null; rm -f $$log; exit 130' INT TERM; \
	echo "make test: the tests on the wall clock (the logtools ones beside them at nice 19, their report next)"; \
	$(VENV)/bin/python -m pytest -q --durations=15 -m "processes and not load_tolerant and not alone" \
		|| status=$$?; \
	wait $$bg || status=$$?; \
	echo "make test: the in-process logtools tests (nice 19)"; cat $$log; rm -f $$log; \
	echo "make test: the real-time ArduCopter flight, alone"; \
	$(VENV)/bin/python -m pytest -q --durations=15 -m alone || status=$$?; \
	exit $$status

bench: $(STAMP)
	$(VENV)/bin/python -m bench.run_all --write-docs

docs: $(STAMP)
	$(VENV)/bin/python docs/regenerate.py

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis

# aeroswarm: every target sets up its own virtual environment first, so a fresh clone needs only
# Python 3.11 and make. `make run` flies the default mission, `make test` runs the tests.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= runs/latest

.PHONY: setup run test test-fast lint bench docs check-docs fuzz clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# The control math (DMPC, estimator, inner loops) compiled with mypyc at install (setup.py,
# autopilot/_native.py), and again in place when a source differs from the one compiled. Without
# a C compiler it runs interpreted.
NATIVE := $(VENV)/.native-stamp
$(NATIVE): $(STAMP) setup.py autopilot/_native.py \
	    $(wildcard autopilot/dmpc/*.py autopilot/control/*.py)
	@$(PY) -c "import sys, autopilot._native as n; sys.exit(n.native_state().usable or n.pure_requested())" \
	  && $(PY) setup.py -q build_ext --inplace || true
	touch $@

setup: $(STAMP) $(NATIVE)

run: setup
	$(VENV)/bin/aeroswarm run scenarios/paper.toml --out $(OUT)

test: setup check-docs
	$(PY) -m pytest -q -p no:cacheprovider tests

test-fast: setup
	$(PY) -m pytest -q -p no:cacheprovider tests/unit

lint: setup
	$(VENV)/bin/ruff check autopilot gcs sim tests bench
	$(VENV)/bin/mypy

bench: setup
	$(PY) bench/run.py

docs: setup
	$(VENV)/bin/aeroswarm params --markdown > docs/params.md

check-docs: setup
	@$(VENV)/bin/aeroswarm params --markdown | diff -u docs/params.md - \
	  || (echo "docs/params.md is stale: run 'make docs'"; exit 1)

# Fuzzing: the hypothesis fuzz tests with many more examples, then each atheris (libFuzzer)
# target for FUZZ_TIME seconds. Crashing inputs land in runs/fuzz/crash-*; keep each as an
# @example in tests/fuzz. The corpus grows in runs/fuzz/corpus/ from run to run.
FUZZ_TIME     ?= 60
FUZZ_EXAMPLES ?= 2000
FUZZ_TARGETS  ?= codec server ground autopilot_hil wire
fuzz: setup
	$(PY) -m pip install -q -e '.[fuzz]'
	FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(PY) -m pytest -q -p no:cacheprovider tests/fuzz
	@for t in $(FUZZ_TARGETS); do \
	  mkdir -p runs/fuzz/corpus/$$t; \
	  seeds=$$( [ -d tests/fuzz/seeds/$$t ] && echo tests/fuzz/seeds/$$t ); \
	  echo "atheris $$t: $(FUZZ_TIME) s (log runs/fuzz/$$t.log)"; \
	  $(PY) tests/fuzz/atheris_mavlink.py $$t -max_total_time=$(FUZZ_TIME) \
	    -artifact_prefix=runs/fuzz/ runs/fuzz/corpus/$$t $$seeds > runs/fuzz/$$t.log 2>&1 \
	    || { tail -n 40 runs/fuzz/$$t.log; exit 1; }; \
	  grep '^Done' runs/fuzz/$$t.log; \
	done

clean:
	rm -rf $(VENV) runs build .pytest_cache .mypy_cache .ruff_cache .hypothesis
	find autopilot -name '*.so' -delete

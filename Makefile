# The two commands of the README, and what stands behind them.
#   make demo    set up .venv and run the main job on the simulated testbed
#   make bench   the performance scripts in benchmarks/ (JSON each)
#   make test    set up .venv with the test tools and run the fast test suite (what CI runs)
#   make test-all  also the slow end-to-end checks
#   make mutate  mutation testing of the science and safety core (not in CI; docs/testing.md)
#   make corpus  regenerate the models' training corpus on the sim (corpus/, about 40 min on
#                2 cores; skips sessions already complete) and its sample in datasets/sample/

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
# torch, when an extra asks for it, is pinned to 2.13.0 in pyproject.toml: that pin takes the
# CPU build; an open range would pull a CUDA build of several GB.

.PHONY: demo test test-all lint bench clean corpus mutate

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# One stamp per set of extras, redone when pyproject.toml changes.
$(VENV)/.stamp-demo: pyproject.toml | $(BIN)/python
	$(PIP) install --quiet -e '.[lab,plot]'
	touch $@

$(VENV)/.stamp-dev: pyproject.toml | $(BIN)/python
	$(PIP) install --quiet -e '.[dev,lab,plot,hw,ml,cough,viz,audio,dask]'
	touch $@

demo: $(VENV)/.stamp-demo
	$(BIN)/aerosafe validate protocols/*.yaml
	$(BIN)/aerosafe plan protocols/quickstart.yaml
	rm -rf datasets/demo-quickstart runs/demo-compartment
	$(BIN)/aerosafe run protocols/quickstart.yaml --out datasets/demo-quickstart
	$(BIN)/aerosafe analyze datasets/demo-quickstart
	$(BIN)/aerosafe train --data datasets/sample --model compartment --out runs/demo-compartment
	$(BIN)/aerosafe place --model runs/demo-compartment --cough-cell 1,1 --orientation N \
		--purifier-at 0,0
	$(BIN)/aerosafe sim trial --cough-cell 1,1 --orientation N --ac on:low --purifier 0,1:3 \
		--out datasets/demo-trial.parquet --plot datasets/demo-trial.png

test: $(VENV)/.stamp-dev
	$(BIN)/python -m pytest -m "not slow and not hardware" -q

test-all: $(VENV)/.stamp-dev
	$(BIN)/python -m pytest -q

lint: $(VENV)/.stamp-dev
	$(BIN)/ruff check aerosafe_daq tests benchmarks

bench: $(VENV)/.stamp-dev
	@for b in benchmarks/bench_*.py; do [ -e "$$b" ] || continue; $(BIN)/python $$b; done

# Mutation testing of the science and safety core, each module in its own copy against its
# own tests ([tool.aerosafe.mutation.modules] in pyproject.toml; scripts/mutate.py):
# MODULES=orchestrator.ledger runs one module, MUTANTS='<glob>' some of its mutants.
MODULES ?=
MUTANTS ?=
mutate: $(VENV)/.stamp-dev
	$(PIP) install --quiet 'mutmut>=3.10,<4'
	$(BIN)/python scripts/mutate.py $(MODULES) $(if $(MUTANTS),--mutants '$(MUTANTS)')

corpus: $(VENV)/.stamp-demo
	$(BIN)/python analysis/make_corpus.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis

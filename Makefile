# Two commands for a fresh machine with Python 3.11+ and make:
#   make demo        run the main job on its embedded default and show the result
#   make test        run the test suite (two workers; then the real-time rigs alone, see tests/conftest.py)
#   make test-fast   only the quick pure and in-process tests (no child processes, nothing slow)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast bench results clean env

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "spray-hil needs Python 3.11+, found " + sys.version' 
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,fast,foxglove,dask]'
	@touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(BIN)/spray-hil demo --out out/demo

# two workers (this project's build machines have two cores); the real-time rigs run alone
# afterwards, so that no test on the other core stalls their drives past the safety limits
XDIST := -n 2

test: $(STAMP)
	$(BIN)/python -m pytest -q $(XDIST) -m "not realtime"
	$(BIN)/python -m pytest -q -m realtime

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q $(XDIST) -m "not processes and not slow"

bench: $(STAMP)
	$(BIN)/spray-hil bench sim
	$(BIN)/spray-hil bench hil
	$(BIN)/spray-hil bench telemetry

results: $(STAMP)
	$(BIN)/python tools/make_results.py

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis

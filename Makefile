# Two commands for a fresh machine with Python 3.11+ and make:
#   make demo        run the main job on its embedded default and show the result
#   make test        run the test suite (in parallel: real-time rigs one at a time, see tests/conftest.py)
#   make test-fast   only the pure and in-process tests (no child processes)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast bench results clean env

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "spray-hil needs Python 3.11+, found " + sys.version' 
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,fast]'
	@touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(BIN)/spray-hil demo --out out/demo

# two workers (this project's build machines have two cores); --dist loadgroup keeps the
# xdist_group("realtime") tests on one worker, one after another
XDIST := -n 2 --dist loadgroup

test: $(STAMP)
	$(BIN)/python -m pytest -q $(XDIST)

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not processes" $(XDIST)

bench: $(STAMP)
	$(BIN)/spray-hil bench sim
	$(BIN)/spray-hil bench hil
	$(BIN)/spray-hil bench telemetry

results: $(STAMP)
	$(BIN)/python tools/make_results.py

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis

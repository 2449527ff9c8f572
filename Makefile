# Two commands for a fresh machine with Python 3.11+ and make:
#   make demo   run the main job on its embedded default and show the result
#   make test   run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench results clean env

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "spray-hil needs Python 3.11+, found " + sys.version' 
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,fast]'
	@touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(BIN)/spray-hil demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/spray-hil bench sim
	$(BIN)/spray-hil bench hil
	$(BIN)/spray-hil bench telemetry

results: $(STAMP)
	$(BIN)/python tools/make_results.py

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis

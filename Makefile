# All set-up happens here: `make demo` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo simulate test bench dbc clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

## demo: the main job: the firmware against the HIL on the horizontal scenario
demo: $(STAMP)
	$(BIN)/aac hil --scenario horizontal --planner fmpa3 --out out/demo

## simulate: the model alone, every scenario with the default planner
simulate: $(STAMP)
	$(BIN)/aac simulate --scenario wave --planner washout --out out/wave

## test: the whole test suite
test: $(STAMP)
	$(BIN)/python -m pytest -q

## bench: speed benchmarks (run on demand, never in CI)
bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) out .pytest_cache

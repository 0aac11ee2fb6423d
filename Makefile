# robolabel: `make demo` and `make test` are the whole quick start; both set up first.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEMO    ?= demo-out

.PHONY: setup demo test test-fast lint format bench clean

setup: $(STAMP)

# System libraries first (apt as root, otherwise the one command to run), then the venv with
# every extra so that each hardware backend is usable after set-up.
$(STAMP): pyproject.toml scripts/setup-system.sh
	bash scripts/setup-system.sh
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[hardware,dev]'
	touch $(STAMP)

demo: setup
	$(BIN)/robolabel demo --out $(DEMO) --force

# Default suite, then the slow-marked checks.
test: setup
	$(BIN)/python -m pytest -q -m "not slow and not hardware"
	$(BIN)/python -m pytest -q -m "slow and not hardware" || [ $$? -eq 5 ]

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow and not hardware"

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: setup
	$(BIN)/robolabel bench sim

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache

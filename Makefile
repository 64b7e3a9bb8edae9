# Two entry points that work on a fresh machine: `make demo` and `make test`.
# Each creates (or refreshes, when pyproject.toml changed) a local virtual environment first.

PYTHON ?= python3
VENV ?= .venv
# torch's CPU build: on our machines this version lies on disk; elsewhere point pip at a CPU index
# (e.g. PIP_EXTRA_INDEX_URL) before running make, or a large CUDA build is downloaded.
TORCH ?= torch==2.13.0
DEMO_DIR ?= demo_out

BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck format venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/umi demo --out $(DEMO_DIR)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# mypy over every package ([tool.mypy] in pyproject.toml; strict on schemas/).
typecheck: $(STAMP)
	$(BIN)/mypy

# Two test processes (pytest-xdist); the modules that share a fixture's work stay in one
# (tests/conftest.py). TEST_JOBS=0 runs them in this one.
TEST_JOBS ?= 2

test: lint typecheck
	$(BIN)/pytest -n $(TEST_JOBS) --dist loadgroup

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

clean:
	rm -rf $(VENV) $(DEMO_DIR) .pytest_cache .ruff_cache .mypy_cache

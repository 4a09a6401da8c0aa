# The front door: `make demo` runs the main job, `make test` runs the checks.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-fast lint format bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[interop,filters,dev]'
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/mamps demo

# Python everywhere in the repository, docs/ scripts included (not the code blocks in .md files,
# whose comments are aligned by hand).
LINTED := src tests benchmarks examples docs
RUFF_FORMAT := $(BIN)/ruff format --extend-exclude '*.md'

lint: install
	$(BIN)/ruff check $(LINTED)
	$(RUFF_FORMAT) --check $(LINTED)
	$(BIN)/mypy

# Tests run in $(TEST_WORKERS) pytest-xdist processes (default: one per CPU core, at most 8)
# that share one JAX compilation cache (tests/conftest.py), kept in .pytest_cache between runs: a fresh
# clone compiles every program once, a second run reuses them. `make test TEST_CACHE=`
# compiles afresh.
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 2); echo $$(( n < 8 ? n : 8 )))
TEST_CACHE ?= $(CURDIR)/.pytest_cache/jax-compilation
PYTEST := MAMPS_TEST_JAX_CACHE=$(TEST_CACHE) $(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadgroup

# Every test, the slow ones included (CI runs this).
test: lint
	$(PYTEST)

# The edit-test loop: every module's core behaviour, without the tests marked slow.
test-fast: install
	$(PYTEST) -m "not slow"

format: install
	$(RUFF_FORMAT) $(LINTED)
	$(BIN)/ruff check --fix $(LINTED)

bench: install
	$(BIN)/python benchmarks/world_step.py
	$(BIN)/python benchmarks/shield.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache .hypothesis

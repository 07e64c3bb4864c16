# `make run` and `make test` bootstrap .venv themselves (Python 3.11, pinned dependencies).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[all,dev]"
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/caldec migrate
	$(BIN)/caldec seed
	$(BIN)/caldec serve

lint: $(STAMP)
	$(BIN)/ruff check caldec/client caldec/__init__.py caldec/_version.py models service tests bench migrations experiments cli
	$(BIN)/ruff format --check caldec/client caldec/__init__.py caldec/_version.py models service tests bench migrations experiments cli
	$(BIN)/mypy

# two pytest processes, each taking whole files (module fixtures such as live servers are made
# once): about 25 minutes on this 2-core machine, against 33-37 in one process
TEST_WORKERS ?= 2

test: $(STAMP) lint
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(BIN)/python bench/choose_arm.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache caldec.db caldec.db-wal caldec.db-shm

# scape-testbed: the two set-up-and-go commands (see README.md).
#   make demo   install what is needed, then run the quickstart scenario end to end
#   make test   install what is needed (with test extras), then run the test suite
VENV ?= .venv
OUT ?= runs/quickstart
# the suite runs on every CPU (pytest-xdist), one test file per worker at a time (a file's
# module fixtures are built once), the longest files first (tests/conftest.py); pass
# PYTEST_ARGS= to run it in one process
PYTEST_ARGS ?= -n auto --dist loadfile --no-loadscope-reorder

.PHONY: demo test test-all install install-test bench clean

demo: install
	$(VENV)/bin/scape run scenarios/quickstart.toml --out $(OUT)

test: install-test
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

test-all: install-test
	$(VENV)/bin/python -m pytest -m "slow or not slow" $(PYTEST_ARGS)

install:
	bash scripts/install.sh

install-test:
	bash scripts/install.sh --test

bench: install
	$(VENV)/bin/python -m benchmarks

clean:
	rm -rf runs .pytest_cache

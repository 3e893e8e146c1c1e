# RF-Annotate: `make demo` annotates a shipped bag; `make test` runs the whole test suite.
# Both set everything up on a fresh Debian 12 machine (apt packages, .venv, ROS 2 wheels, msgs).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
DEMO_BAG ?= bags/touching
DEMO_OUT ?= out/demo

.PHONY: setup demo test lint check clean

setup:
	@bash scripts/setup_env.sh

demo: setup
	@rm -rf $(DEMO_OUT)
	$(VENV)/bin/rf-annotate annotate $(DEMO_BAG) --out $(DEMO_OUT)
	$(VENV)/bin/rf-annotate evaluate $(DEMO_OUT)

test: setup
	@bash scripts/run_tests.sh

lint: setup
	$(VENV)/bin/ruff check rf_annotate_core rf_annotate_ros test benchmarks
	$(VENV)/bin/mypy

check: lint test

clean:
	rm -rf build install log out .pytest_cache .mypy_cache .ruff_cache

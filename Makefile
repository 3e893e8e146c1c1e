# RF-Annotate: `make demo` annotates a shipped bag; `make test` runs the whole test suite.
# Both set everything up on a fresh Debian 12 machine (apt packages, .venv, ROS 2 wheels, msgs).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
DEMO_BAG ?= bags/touching
DEMO_OUT ?= out/demo

.PHONY: setup demo test test-latest lock lint check clean

setup:
	@bash scripts/setup_env.sh

demo: setup
	@rm -rf $(DEMO_OUT)
	$(VENV)/bin/rf-annotate annotate $(DEMO_BAG) --out $(DEMO_OUT)
	$(VENV)/bin/rf-annotate evaluate $(DEMO_OUT) --figure $(DEMO_OUT)/pixels.png

test: setup
	@bash scripts/run_tests.sh

# The same suite in a second venv with the newest versions setup.py's ranges allow (no lock),
# so that breakage from upstream shows before a user meets it. Not part of .ci/run.
LATEST := RF_ANNOTATE_VENV=$(CURDIR)/.venv-latest RF_ANNOTATE_INSTALL=$(CURDIR)/build/install-latest
test-latest:
	@$(LATEST) RF_ANNOTATE_LATEST=1 bash scripts/setup_env.sh
	@$(LATEST) bash scripts/run_tests.sh

# Resolve the locks afresh (newest versions the ranges allow); then run `make test`.
lock: setup
	@bash scripts/lock.sh

lint: setup
	$(VENV)/bin/ruff check rf_annotate_core rf_annotate_ros test benchmarks
	$(VENV)/bin/mypy

check: lint test

clean:
	rm -rf build install log out .pytest_cache .mypy_cache .ruff_cache .venv-latest

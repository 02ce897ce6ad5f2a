# Thin calls of the dlpose CLI. On a fresh clone `make test` and `make demo` are one command each:
# both build the virtual environment first when it is missing or older than pyproject.toml.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DLPOSE := $(BIN)/dlpose
JOBS ?= 2
# This workplace's pip config names local package folders that may be absent; pip warns about
# each one on every lookup. The filter keeps those lines out of the log and nothing else.
PIP_NOISE := is ignored: it is neither a file nor a directory

.PHONY: install test demo quality reproduce bench lint format clean gpu-check

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]' 2> >(grep -v "$(PIP_NOISE)" >&2)
	touch $(STAMP)

# pytest exits 5 when it collects no test: make treats that as a failure, as CI must.
test: install
	$(BIN)/python -m pytest

demo: install
	$(DLPOSE) run --preset demo --workdir work/demo --jobs $(JOBS)
	$(DLPOSE) metrics --preset demo --workdir work/demo
	@echo "report: work/demo/report/index.html"

# The demo's data and a Path2Pose close to the paper's size, trained for under an hour on a
# 2-core CPU (issue 15's figures); niced, as the machine may be shared.
quality: install
	nice -n 19 $(DLPOSE) run --preset quality --workdir work/quality --jobs $(JOBS)
	$(DLPOSE) metrics --preset quality --workdir work/quality

reproduce: install
	$(DLPOSE) run --preset paper --workdir work/paper --jobs $(JOBS)
	$(DLPOSE) metrics --preset paper --workdir work/paper

bench: install
	$(DLPOSE) bench --workdir work

# On a machine with a CUDA GPU: one epoch of Path2Pose at the paper's settings with AMP,
# checked (autocast, finite losses, AMP ~ float32, resume) and timed; exit code 0 = passed.
gpu-check: install
	$(DLPOSE) gpu-check --out work/gpu-check $(if $(wildcard work/demo/dataset/train.npy),--dataset work/demo/dataset)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

clean:
	rm -rf work .pytest_cache .ruff_cache build *.egg-info
	find . -name __pycache__ -type d -prune -not -path './.venv/*' -exec rm -rf {} +

SHELL := /bin/bash
# Thin calls of the dlpose CLI. On a fresh clone `make test` and `make demo` are one command each.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# This workplace's pip config names local indexes that may be absent; silence their warnings.
PIP := $(BIN)/pip --quiet --disable-pip-version-check

.PHONY: install test demo reproduce bench lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install -e '.[dev]' 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
	touch $(STAMP)

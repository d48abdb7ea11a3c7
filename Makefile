# Developer entry points. `make test` is what CI runs (see .ci/run).
SHELL := /bin/bash
.DEFAULT_GOAL := test

PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# e.g. TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu for a CPU-only torch wheel
TORCH_INDEX_URL ?=
CLIENT := clients/python

.PHONY: venv lint format test serve openapi

venv: $(STAMP)

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# Reinstall whenever pyproject.toml (or the client's) changes.
$(STAMP): pyproject.toml $(wildcard $(CLIENT)/pyproject.toml) | $(BIN)/python
	$(BIN)/pip install $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL) )torch==2.13.0
	$(BIN)/pip install -e '.[test]'
	if [ -f $(CLIENT)/pyproject.toml ]; then $(BIN)/pip install -e $(CLIENT); fi
	touch $@

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: venv
	$(BIN)/ruff check --select I --fix .
	$(BIN)/ruff format .

test: venv lint
	$(BIN)/pytest

# e.g. make serve SERVE_ARGS="--model runs/x/export --port 8080"
SERVE_ARGS ?=
serve: venv
	$(BIN)/occupancy serve $(SERVE_ARGS)

# Regenerate the committed OpenAPI document (tests/test_service_ops.py fails when it is stale).
openapi: venv
	$(BIN)/occupancy openapi > openapi/openapi.json

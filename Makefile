# Developer entry points. `make test` is what CI runs (see .ci/run).
SHELL := /bin/bash
.DEFAULT_GOAL := test

PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# e.g. TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu for a CPU-only torch wheel
TORCH_INDEX_URL ?=

.PHONY: venv lint format test serve openapi

venv: $(STAMP)

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# Reinstall whenever pyproject.toml changes. It installs the client package too (occupancy_client, from
# clients/python/src): the service speaks its protocol module.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL) )torch==2.13.0
	$(BIN)/pip install -e '.[test]'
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

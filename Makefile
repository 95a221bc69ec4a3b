# vo-adapt: the Makefile wraps the CLI and nothing more.
# `make demo` and `make test` each bootstrap .venv on their own (torch pinned, installed first).

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
TORCH_VERSION := 2.13.0

# Demo data lives under data/demo (ignored by git).
DEMO := data/demo
RAW ?= $(DEMO)/raw
STORE10 ?= $(DEMO)/store_10hz.zarr
RATE ?= 40
IN ?= $(STORE10)
OUT ?= $(DEMO)/store_$(RATE)hz.zarr
REGIME ?= all
STORE ?= $(STORE10)
# `make train`: one or more stores, the config (section `train` = the paper, `demo` = short), run dir.
TRAIN_DATA ?= $(STORE10)
TRAIN_CONFIG ?= configs/train.yaml
TRAIN_SECTION ?= train
TRAIN_OUT ?= runs/train
ENCODER ?=
TRAIN_ARGS ?=

.PHONY: venv demo experiment test test-all test-fast upsample augment train bench clean-demo help

help:
	@echo "make demo      run the whole pipeline on generated fixture scenes"
	@echo "make experiment [EXPERIMENT_ARGS='--tiny']  the paper's protocol on hard scenes (docs/experiment.md)"
	@echo "make test      run the test suite (slow tests included, long ones not: make test-all)"
	@echo "make upsample RATE=40 [IN=...] [OUT=...]"
	@echo "make augment REGIME=blur [STORE=...]"
	@echo "make train TRAIN_DATA='a.zarr b.zarr' ENCODER=DIR [TRAIN_SECTION=demo] [TRAIN_OUT=runs/NAME] [TRAIN_ARGS='--resume']"
	@echo "make bench"

venv: $(STAMP)

# Re-install only when pyproject.toml changes; torch first, pinned, from the local wheel.
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@$(BIN)/python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$(TORCH_VERSION)')" 2>/dev/null \
		|| $(BIN)/pip install --quiet "torch==$(TORCH_VERSION)"
	$(BIN)/pip install --quiet -e ".[dev]"
	@touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not long"

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow and not long"

demo: $(STAMP)
	$(BIN)/python pipelines/demo.py

# `make experiment`: settings in configs/experiment.yaml; EXPERIMENT_ARGS='--tiny' for a smoke run.
EXPERIMENT_ARGS ?=
experiment: $(STAMP)
	$(BIN)/python pipelines/experiment.py $(EXPERIMENT_ARGS)

upsample: $(STAMP)
	$(BIN)/vo-data upsample $(IN) $(OUT) --rate-hz $(RATE)

augment: $(STAMP)
	$(BIN)/vo-data augment $(STORE) --regime $(REGIME)

train: $(STAMP)
	$(BIN)/vo-rl train $(foreach d,$(TRAIN_DATA),--data $(d)) --config $(TRAIN_CONFIG) \
		--section $(TRAIN_SECTION) --out $(TRAIN_OUT) $(if $(ENCODER),--encoder $(ENCODER)) $(TRAIN_ARGS)

bench: $(STAMP)
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean-demo:
	rm -rf $(DEMO)

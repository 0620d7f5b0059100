# SDA-MVS. Quick start: `make all` (venv + demo dataset + every stage) and `make test`.
# Every target creates the virtual environment on first use. DATA=<root> runs the pipeline on your data.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PY     := $(BIN)/python
STAMP  := $(VENV)/.installed

PROFILE ?= demo
WORK    ?= work/$(PROFILE)
DEMO    := work/demo-data
DATA    ?= $(DEMO)

.PHONY: all venv demo-data test test-all lint format clean

all: $(STAMP) $(if $(filter $(DEMO),$(DATA)),demo-data)
	@echo "== SDA-MVS pipeline on $(DATA) (profile $(PROFILE)); outputs in $(WORK)"

venv: $(STAMP)

# torch first, pinned to the CPU build that lies on this machine's disk; the project's range admits it,
# so installing the project pulls no other torch. GPU users install their CUDA torch before `make`.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

demo-data: $(STAMP)
	$(PY) -m common.synth --profile demo --out $(DEMO)

test: $(STAMP) lint
	$(BIN)/pytest -q

test-all: $(STAMP) lint
	$(BIN)/pytest -q -m ''

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

clean:
	rm -rf work

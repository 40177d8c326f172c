# ffsm: make demo | make test | make serve | make train | make bench
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test serve train bench lint install clean

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[train,serve,fmu,validate,mujoco,dev,ray]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/ffsm demo

# The suite in TEST_WORKERS processes (pytest-xdist; CI's machine has 2 cores). TEST_WORKERS=0: one process.
TEST_WORKERS ?= 2

test: lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS)

serve: $(STAMP)
	$(BIN)/ffsm serve

train: $(STAMP)
	$(BIN)/ffsm train --preset residual-limits --targets domain --starts mixed --seed 1 --residual-scale 0.2 \
		--bc-weight-end 0.3 --bc-decay-steps 600000 --her-fraction 0.5 --her-horizon 200 \
		--wall-time-s 3900 --out runs/shipped

bench: $(STAMP)
	$(BIN)/python -m bench

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV) build *.egg-info

# make test / make demo work on a fresh machine: they create .venv and install into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH := torch==2.13.0

.PHONY: install test demo bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

# torch first, pinned, so that no loose requirement pulls a multi-GB CUDA build.
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install $(TORCH)
	$(BIN)/pip install -e '.[test]'
	touch $@

install: $(VENV)/.installed

test: install
	$(BIN)/python -m pytest $(PYTEST_ARGS)

demo: install
	$(BIN)/prefeval evaluate --env examples/thesis/environment.yaml --demos examples/thesis/participants.jsonl

$(VENV)/.bench-installed: $(VENV)/.installed
	$(BIN)/pip install -e '.[test,bench]'
	touch $@

bench: $(VENV)/.bench-installed
	$(BIN)/python bench/irl_iteration.py
	$(BIN)/python bench/batched_participants.py
	$(BIN)/python bench/objectworld_evd.py

clean:
	rm -rf $(VENV) build *.egg-info

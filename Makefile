# make test / make demo work on a fresh machine: they create .venv and install into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH := torch==2.13.0

.PHONY: install test lint demo bench bench-pipeline clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

# torch first, pinned, so that no loose requirement pulls a multi-GB CUDA build.
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install $(TORCH)
	$(BIN)/pip install -e '.[test,lint]'
	touch $@

install: $(VENV)/.installed

test: install
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# ruff over the whole tree, mypy over the packages pyproject.toml names ([tool.mypy] files:
# strict on prefeval/, basic on service/, workers/, cli/). Both come with the 'lint' extra.
# Both always run, so one pass lists every finding; either failing fails the target.
lint: install
	@status=0; \
	$(BIN)/ruff check . || status=1; \
	$(BIN)/mypy || status=1; \
	exit $$status

# The thesis study, embedded (SQLite, a local MLflow store, jobs in-process), in demo/; it
# ends by writing the study report to demo/report/ and printing where report.html is.
# DEMO_DIR=... runs it elsewhere; running it again changes nothing but the report's date.
DEMO_DIR ?= demo
demo: install
	mkdir -p $(DEMO_DIR)
	cd $(DEMO_DIR) && env -u PREFEVAL_DATABASE_URL -u PREFEVAL_BROKER_URL -u MLFLOW_TRACKING_URI $(CURDIR)/$(BIN)/prefeval demo

# make bench: the benchmarks in their own venv, so that imitation (the 'bench' extra) and its
# dependencies never enter .venv. torch first, pinned, as above. Results: bench/results/.
# BENCH_ARGS=--quick for a fast run.
BENCH_VENV := .venv-bench
BENCH_BIN := $(BENCH_VENV)/bin
BENCH_ARGS ?=

$(BENCH_BIN)/python:
	$(PYTHON) -m venv $(BENCH_VENV)
	echo '*' > $(BENCH_VENV)/.gitignore
	$(BENCH_BIN)/pip install --upgrade pip

$(BENCH_VENV)/.installed: $(BENCH_BIN)/python pyproject.toml
	$(BENCH_BIN)/pip install $(TORCH)
	$(BENCH_BIN)/pip install -e '.[bench]'
	touch $@

bench: $(BENCH_VENV)/.installed
	$(BENCH_BIN)/python bench/irl_iteration.py $(BENCH_ARGS)
	$(BENCH_BIN)/python bench/batched_participants.py $(BENCH_ARGS)
	$(BENCH_BIN)/python bench/objectworld_evd.py $(BENCH_ARGS)
	$(BENCH_BIN)/python bench/coinworld_scale.py $(BENCH_ARGS)

# The pipeline's own figures: queue overhead, end to end with two workers, the API under
# load, MLflow logging. They need the PostgreSQL and Redis that .ci/run starts.
bench-pipeline: install
	$(BIN)/python bench/queue_throughput.py $(BENCH_ARGS)
	$(BIN)/python bench/api_load.py $(BENCH_ARGS)
	$(BIN)/python bench/mlflow_logging.py --server $(BENCH_ARGS)

clean:
	rm -rf $(VENV) build *.egg-info $(DEMO_DIR)

# make test / make demo work on a fresh machine: they create .venv and install into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH := torch==2.13.0

.PHONY: install install-runtime lock test test-fast lint demo docs bench bench-pipeline clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

# torch first, pinned, --no-deps: no loose requirement then pulls a multi-GB CUDA build, and
# its dependencies come from the lock. Everything else is the hashed lock of requirements/
# (make lock), then prefeval itself, editable, without dependencies.
# install-runtime (make demo): the runtime lock only. install (make test, make lint): the
# same pins plus the test and lint extras.
$(VENV)/.installed-runtime: $(BIN)/python pyproject.toml requirements/runtime.txt
	$(BIN)/pip install --no-deps $(TORCH)
	$(BIN)/pip install --require-hashes -r requirements/runtime.txt
	$(BIN)/pip install --no-deps -e .
	$(BIN)/pip check
	touch $@

$(VENV)/.installed: $(VENV)/.installed-runtime requirements/dev.txt
	$(BIN)/pip install --require-hashes -r requirements/dev.txt
	$(BIN)/pip check
	touch $@

install-runtime: $(VENV)/.installed-runtime
install: $(VENV)/.installed

# --durations=25: the slowest set-ups and tests, printed at every run, so a slow one shows.
# -n $(TEST_PROCESSES): pytest-xdist, a test file to each process at a time (--dist loadfile:
# a module's fixtures are made once). Most of the suite waits on servers, workers and
# subprocesses, so even on two cores three processes beat two (on a quiet 2-core machine:
# 4 min 18 s to 4 min 38 s, against 5 min 20 s with two). TEST_PROCESSES=0 runs in one
# process. Each process has a Redis database of its own (tests/conftest.py), at most 4.
TEST_PROCESSES ?= 3
XDIST = $(if $(filter 0,$(TEST_PROCESSES)),,-n $(TEST_PROCESSES) --dist loadfile)
test: install
	$(BIN)/python -m pytest $(XDIST) --durations=25 $(PYTEST_ARGS)

# The unit and service tiers only (tests/prefeval, tests/cli, tests/service): no real worker,
# server or browser. The tiers are markers set by folder (tests/conftest.py).
test-fast: install
	$(BIN)/python -m pytest $(XDIST) -m "unit or service" --durations=10 $(PYTEST_ARGS)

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
demo: install-runtime
	mkdir -p $(DEMO_DIR)
	cd $(DEMO_DIR) && env -u PREFEVAL_DATABASE_URL -u PREFEVAL_BROKER_URL -u MLFLOW_TRACKING_URI $(CURDIR)/$(BIN)/prefeval demo

# The "real output" blocks of README.md and docs/*.md (between <!-- output: NAME --> and
# <!-- /output -->), printed again by the code: tools/docs_blocks.py runs each command, in the
# embedded mode in a temporary folder, and writes a block where it differs beyond ids, times
# and versions. tests/cli/test_docs_blocks.py fails until this has run.
docs: install-runtime
	$(BIN)/python -m tools.docs_blocks

# make bench: the benchmarks in their own venv, so that imitation (the 'bench' extra) and its
# dependencies never enter .venv. torch first, pinned, then requirements/bench.txt, as above.
# Results: bench/results/.
# BENCH_ARGS=--quick for a fast run.
BENCH_VENV := .venv-bench
BENCH_BIN := $(BENCH_VENV)/bin
BENCH_ARGS ?=

$(BENCH_BIN)/python:
	$(PYTHON) -m venv $(BENCH_VENV)
	echo '*' > $(BENCH_VENV)/.gitignore
	$(BENCH_BIN)/pip install --upgrade pip

$(BENCH_VENV)/.installed: $(BENCH_BIN)/python pyproject.toml requirements/bench.txt
	$(BENCH_BIN)/pip install --no-deps $(TORCH)
	$(BENCH_BIN)/pip install --require-hashes -r requirements/bench.txt
	$(BENCH_BIN)/pip install --no-deps -e .
	$(BENCH_BIN)/pip check
	touch $@

bench: $(BENCH_VENV)/.installed
	$(BENCH_BIN)/python bench/irl_iteration.py $(BENCH_ARGS)
	$(BENCH_BIN)/python bench/batched_participants.py $(BENCH_ARGS)
	$(BENCH_BIN)/python bench/objectworld_evd.py $(BENCH_ARGS)
	$(BENCH_BIN)/python bench/coinworld_scale.py $(BENCH_ARGS)

# The pipeline's own figures: queue overhead, end to end with two workers, the API under
# load, one submit's server CPU against its stack's floor, MLflow logging, one more
# participant's cost. They need the PostgreSQL and Redis that .ci/run starts.
bench-pipeline: install
	$(BIN)/python bench/queue_throughput.py $(BENCH_ARGS)
	$(BIN)/python bench/api_load.py $(BENCH_ARGS)
	$(BIN)/python bench/submit_cost.py --pure-python --floor
	$(BIN)/python bench/mlflow_logging.py --server $(BENCH_ARGS)
	$(BIN)/python bench/pipeline_marginal.py

# make lock: the hashed lock files requirements/*.txt from pyproject.toml, with pip-compile
# in a venv of its own; existing pins are kept unless LOCK_ARGS=--upgrade. runtime.txt is
# the dependencies, dev.txt adds the test and lint extras, bench.txt the bench extra; both
# are constrained to runtime.txt's pins, so every venv runs the same runtime versions.
# torch is resolved, pinned to $(TORCH), so that its own dependencies are locked, but left out
# of the files (installed first, above). For that pip must find torch's CPU build: the
# development machine's PIP_FIND_LINKS has it; elsewhere set
# PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu. A CUDA build would bring
# nvidia-* packages: the recipe fails on them.
LOCK_VENV := .venv-lock
LOCK_BIN := $(LOCK_VENV)/bin
LOCK_ARGS ?=
COMPILE := CUSTOM_COMPILE_COMMAND="make lock" $(LOCK_BIN)/pip-compile --quiet --generate-hashes \
	--strip-extras --unsafe-package torch --no-emit-index-url --no-emit-find-links \
	-c $(LOCK_VENV)/torch.txt $(LOCK_ARGS)

$(LOCK_BIN)/pip-compile:
	$(PYTHON) -m venv $(LOCK_VENV)
	echo '*' > $(LOCK_VENV)/.gitignore
	$(LOCK_BIN)/pip install --upgrade pip pip-tools==7.7.0

lock: $(LOCK_BIN)/pip-compile
	echo '$(TORCH)' > $(LOCK_VENV)/torch.txt
	$(COMPILE) -o requirements/runtime.txt pyproject.toml
	$(COMPILE) -c requirements/runtime.txt --extra test --extra lint -o requirements/dev.txt pyproject.toml
	$(COMPILE) -c requirements/runtime.txt --extra bench -o requirements/bench.txt pyproject.toml
	! grep -n '^nvidia-\|^torch==' requirements/*.txt

clean:
	rm -rf $(VENV) build *.egg-info $(DEMO_DIR)

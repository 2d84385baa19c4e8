# Everything a fresh machine needs: `make cell` (the main job) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Every install takes its versions from here (robot PCs too: deploy/INSTALL.md).
LOCK := requirements.lock

.PHONY: cell test checks unit lint typecheck reproduce test-slow bench lock clean

# The system's pip brings uv (pinned by the lock too) and uv installs the
# rest, pip (for pip-tools) included: the same pins, a few times faster.
UV := $(BIN)/uv pip install --quiet -c $(LOCK)

# Python compiles a module the first time a process imports it and keeps the
# bytecode (__pycache__), even where the environment says not to: the tests
# start a hundred processes that import numpy, numba and Zenoh, and each would
# compile them again. Nothing is compiled at install, which would take three
# times as long as the install itself, mostly for modules never imported.
unexport PYTHONDONTWRITEBYTECODE

# Everything: the robot service plus the extras (off-line stage, fcl, plots),
# the test and the development tools.
$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv --without-pip $(VENV)
	$(PYTHON) -m pip --python $(BIN)/python install --quiet -c $(LOCK) uv
	$(UV) --python $(BIN)/python -e '.[all,test,dev]'
	touch $(STAMP)

# The planner's hot path compiled once, into numba's on-disk cache
# (docs/performance.md): its two parts (the candidates' evaluation, the step)
# compile side by side in about 20 s. numba keys its cache on the source
# files, so an edit of one compiles again here, not in every process the
# tests start.
WARM := $(VENV)/.compiled
JITTED := spp_service/model/compiled.py spp_service/planner/static_run.py \
	spp_service/sim/compiled_loop.py spp_service/sim/compiled_tick.py \
	spp_service/sim/compiled_field.py spp_service/sim/compiled_fields.py \
	spp_service/sim/audit.py
WARM_PARTS := $(VENV)/.compiled-evaluation $(VENV)/.compiled-step
$(WARM): $(WARM_PARTS)
	touch $(WARM)
$(VENV)/.compiled-%: $(STAMP) $(JITTED)
	$(BIN)/python -c 'from spp_service.service import warmup; warmup.warm_part("$*"); "$*" == "step" and warmup.warm_part("simulator")'
	touch $@

# One collection of the suite compiles the bytecode of everything the tests
# import, once: pytest's four workers would each compile it again at the same
# time (about 10 s of CPU each).
BYTECODE := $(VENV)/.bytecode
$(BYTECODE): $(STAMP)
	$(BIN)/pytest --collect-only -q > /dev/null
	touch $(BYTECODE)

# The layer check (import-linter) in a venv of its own; it reads the sources.
TOOLS := .venv-tools
TOOLS_STAMP := $(TOOLS)/.installed
$(TOOLS_STAMP): $(LOCK) | $(STAMP)
	$(PYTHON) -m venv --without-pip $(TOOLS)
	$(UV) --python $(TOOLS)/bin/python import-linter
	touch $(TOOLS_STAMP)

## The main job: the simulated three-robot cell with the embedded default configuration.
cell: $(WARM)
	$(BIN)/spp cell

## Lint, type-check and run the default test suite (what CI runs). The two
## parts of the hot path compile first, side by side, and the suite's
## bytecode; then pytest runs its test files on four workers, and the lint and
## mypy beside it (a test that waits on a process or a socket leaves the CPU to
## another worker). A test file stays on one worker, so the cells its module
## fixtures start are started once; the files go out in collection order, the
## long ones first (tests/conftest.py). (pytest itself loads the compiled parts
## once more before its workers start, or compiles them where this checkout's
## cache is cold: tests/conftest.py.)
test: $(STAMP)
	$(MAKE) --no-print-directory -j2 unit checks

checks: lint
	$(MAKE) --no-print-directory typecheck

unit: $(WARM) $(BYTECODE)
	$(BIN)/pytest -n 4 --dist loadfile --no-loadscope-reorder

lint: $(STAMP) $(TOOLS_STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	PYTHONPATH=.:drivers $(TOOLS)/bin/lint-imports --no-cache

typecheck: $(STAMP)
	$(BIN)/mypy

## The paper's on-line results (Tables II and III).
reproduce: $(WARM)
	$(BIN)/spp reproduce table2
	$(BIN)/spp reproduce table3

## Long statistical runs.
test-slow: $(WARM)
	$(BIN)/pytest -m slow

bench: $(WARM)
	$(BIN)/spp bench tick

## Re-pin every dependency after pyproject.toml changed (keeps the pins it can;
## the extras are named one by one: [all] names spp itself, which is no pin;
## `make lock LOCK_FLAGS=--upgrade` moves everything to the newest release).
lock: $(STAMP)
	$(BIN)/pip-compile --quiet --strip-extras --no-emit-index-url --no-emit-find-links \
		--extra offline --extra progress --extra fcl --extra plot --extra console --extra record --extra foxglove --extra test --extra dev --extra lint $(LOCK_FLAGS) --output-file $(LOCK) pyproject.toml

clean:
	rm -rf $(VENV) $(TOOLS) .pytest_cache .mypy_cache .ruff_cache

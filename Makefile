# Two commands do everything: `make sweep` and `make test`. Both create .venv on first use
# with exactly the versions of requirements.lock, then the package itself without resolving
# anything again (EXTRAS=test,gpu adds the CUDA build of the locked JAX).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
LOCK   := requirements.lock
SWEEP  ?= sweeps/demo.yaml
# Optional dependency groups of pyproject.toml beyond the locked `test` set; on a CUDA
# machine: EXTRAS=test,gpu
EXTRAS ?= test
comma  := ,
STAMP  := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))
# The lock tool (uv's pip-compatible resolver), in a venv of its own: never in .venv
UV_VERSION ?= 0.13.15
TOOLS  := .venv-tools

.PHONY: sweep test test-latest venv lock clean bench

# A changed lock or pyproject.toml rebuilds .venv from scratch, so it never keeps packages
# the lock no longer names.
$(STAMP): $(LOCK) pyproject.toml
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --no-deps --require-virtualenv -r $(LOCK)
	$(BIN)/python -m pip install -q --no-deps -e .
	case ",$(EXTRAS)," in *,gpu,*) $(BIN)/python -m pip install -q \
	  "jax[cuda12]==$$($(BIN)/python -c 'import jax; print(jax.__version__)')";; esac
	$(BIN)/python -m pip check
	touch $(STAMP)

venv: $(STAMP)

sweep: $(STAMP)
	$(BIN)/mjx-shm sweep $(SWEEP)

# Tests in TEST_WORKERS processes (pytest-xdist): most of the suite's time is single-threaded
# XLA compilation, so two workers on two cores take about two thirds of the serial time. A
# test file stays in one worker (--dist loadfile), so the programs its module fixtures compile
# are compiled once, not once per worker.
TEST_WORKERS ?= 2
PYTEST_ARGS := -q -n $(TEST_WORKERS) --dist loadfile
test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The suite against the newest releases that pyproject.toml's bounds admit, in a separate
# environment (.venv-latest, rebuilt every time): tells whether `make lock` can move on.
test-latest:
	rm -rf .venv-latest
	$(PYTHON) -m venv .venv-latest
	.venv-latest/bin/python -m pip install -q --upgrade -e ".[test]"
	.venv-latest/bin/python -m pip freeze --exclude-editable \
	  | grep -iE '^(mujoco|mujoco-mjx|jax|jaxlib|numpy|scipy|pytest)==' || true
	.venv-latest/bin/python -m pytest $(PYTEST_ARGS)

# Refresh the lock: the newest releases within pyproject.toml's bounds, for every Python the
# package supports (markers split the versions where a release dropped an older Python).
# Run it when a dependency's bound changes or to move to newer releases, then `make test`.
lock:
	test -x $(TOOLS)/bin/uv || { $(PYTHON) -m venv $(TOOLS) && \
	  $(TOOLS)/bin/python -m pip install -q "uv==$(UV_VERSION)"; }
	$(TOOLS)/bin/uv pip compile pyproject.toml --extra test --universal \
	  --python-version 3.11 --custom-compile-command "make lock" --quiet -o $(LOCK)

# MJX against MuJoCo C on this machine (bench/RESULTS.md); on a GPU use larger BATCHES.
BATCHES ?= 1,8
bench: $(STAMP)
	$(BIN)/python bench/gpu_bench.py --out bench/out/local --batches $(BATCHES) --unrolls 1 --c-batch 8

clean:
	rm -rf $(VENV) .venv-latest $(TOOLS) .pytest_cache

# Two commands do everything: `make sweep` and `make test`. Both create .venv
# and install the package (with its test extras; EXTRAS=test,gpu adds CUDA JAX) on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
SWEEP  ?= sweeps/demo.yaml
# Optional dependency groups of pyproject.toml; on a CUDA machine: EXTRAS=test,gpu
EXTRAS ?= test
comma  := ,
STAMP  := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

.PHONY: sweep test venv clean bench

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP)

venv: $(STAMP)

sweep: $(STAMP)
	$(BIN)/mjx-shm sweep $(SWEEP)

# Tests in TEST_WORKERS processes (pytest-xdist): most of the suite's time is single-threaded
# XLA compilation, so two workers on two cores take about two thirds of the serial time.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS)

# MJX against MuJoCo C on this machine (bench/RESULTS.md); on a GPU use larger BATCHES.
BATCHES ?= 1,8
bench: $(STAMP)
	$(BIN)/python bench/gpu_bench.py --out bench/out/local --batches $(BATCHES) --unrolls 1 --c-batch 8

clean:
	rm -rf $(VENV) .pytest_cache

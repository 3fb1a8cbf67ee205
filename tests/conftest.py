"""Test-wide JAX settings (as diffrax/equinox do): float64, and rank promotion raises so that
frequency x channel x batch shapes can never broadcast silently."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# XLA:CPU's LLVM back end at optimisation level 0 for the tests (unless XLA_FLAGS names a
# level): most of the suite's time is compiling MJX programs that then simulate a second or
# two, and level 0 compiles them about a third faster (the refinement's reverse pass, the
# sharded and the two-process MJX rows). It changes how the code is generated, not what it
# computes: XLA's fast-math is off at every level, so the operations are the same and only
# their rounding may differ where the optimiser fuses a multiply-add or orders a vector
# reduction otherwise (the recorded identify numbers of tests/test_signal_seeds.py move by
# 1.2e-9 relative; every comparison against MuJoCo C holds at its tolerance). Subprocesses
# inherit it; users' processes keep XLA's default.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

from mjx_shm.model import names  # noqa: E402
from mjx_shm.search.loop import EvalResult  # noqa: E402


# A small two-pair sweep definition for the sweep-machinery tests (run with fake evaluators
# whose criterion is smallest at SMALL_SWEEP_TARGET).
SMALL_SWEEP_TARGET = {"Sp": 95000, "Ds": 750, "Swx": 500, "Dwx": 10}


def small_sweep(name: str, max_passes: int, **extra) -> dict:
    """The definition as a YAML-shaped dict: vertical Sp/Ds (3x2) and lateral Swx/Dwx (2x3)."""
    return {
        "name": name,
        "reference": {"synthetic": {"params": "thesis_grid"}},
        **extra,
        "simulation": {"duration": 12.0, "sample_rate": 50.0},
        "pairs": [
            {"motion": "vertical", "params": ["Sp", "Ds"],
             "grid": {"Sp": {"values": [80000, 95000, 100000]}, "Ds": {"values": [0, 750]}}},
            {"motion": "lateral", "params": ["Swx", "Dwx"],
             "grid": {"Swx": {"values": [500, 10000]}, "Dwx": {"values": [0, 10, 20]}}},
        ],
        "loop": {"strategy": "pairwise", "max_passes": max_passes, "rel_tol": None},
    }


class QuadraticEvaluator:
    """A fake evaluator for the sweep machinery: the criterion is 1 + the squared log
    distance to SMALL_SWEEP_TARGET, nothing diverges, nothing is simulated."""

    def __init__(self, fingerprint: str = "fake"):
        self._fingerprint = fingerprint

    def evaluate(self, motion, thetas):
        c = [1 + sum((np.log1p(t[names.PARAM_INDEX[n]]) - np.log1p(v)) ** 2
                     for n, v in SMALL_SWEEP_TARGET.items()) for t in thetas]
        return EvalResult(np.array(c), np.zeros(len(thetas), bool))

    def fingerprint(self):
        return self._fingerprint

"""Sweeps: YAML definitions, the resumable results store, the runner and its CLI."""

from mjx_shm.sweep.config import (
    ConfigError, SweepConfig, load_config, parse_config, with_overrides,
)
from mjx_shm.sweep.runner import run_sweep
from mjx_shm.sweep.store import ResultStore, SweepMismatch

__all__ = ["ConfigError", "SweepConfig", "load_config", "parse_config", "with_overrides",
           "run_sweep", "ResultStore", "SweepMismatch"]

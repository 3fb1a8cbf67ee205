"""Moved to `mjx_shm.simulate` (settings, simulation, backend); kept as a re-export while
code that imports it from here is updated. New code imports from `mjx_shm.simulate`."""

from mjx_shm.simulate.backend import resolve_backend
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation, judged

__all__ = ["SimSettings", "Simulation", "judged", "resolve_backend"]

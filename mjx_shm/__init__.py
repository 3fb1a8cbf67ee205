"""mjx_shm: the simplified seated human model (Wu, TU Delft 2022) on MuJoCo MJX."""

from mjx_shm import xla as _xla

# Before any JAX backend exists (mjx_shm.xla says why).
_xla.configure()

__version__ = "0.1.0"

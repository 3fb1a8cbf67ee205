"""mjx_shm: the simplified seated human model (Wu, TU Delft 2022) on MuJoCo MJX."""

__version__ = "0.1.0"

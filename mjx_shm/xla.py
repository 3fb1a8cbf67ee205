"""XLA compiler flags the package sets for itself, before JAX starts its first backend.

XLA reads `XLA_FLAGS` once, when the first backend is created, so the flags here act only in
a process that imports `mjx_shm` before it runs any JAX computation (the CLI, the tests and
the worker processes all do). A flag already named in the user's `XLA_FLAGS` is left as the
user set it.

Why `--xla_cpu_use_fusion_emitters=false`: with XLA:CPU's newer fusion emitters, the reverse-
mode pass through an MJX physics step inside `lax.scan` spends most of its time in a handful
of small fused kernels (three-element outputs of several hundred operations each) that are
re-evaluated per output index; the legacy elemental emitter compiles the same fusions
without that cost. It changes how kernels are generated, not what they compute (the
gradient tests compare against central differences either way). bench/GRADIENTS.md records
the effect. An unknown flag is a fatal error in XLA, so it is only set for the jaxlib
releases it was checked with.
"""

from __future__ import annotations

import os
from importlib import metadata

# jaxlib releases (major, minor) known to accept the flag (checked in their shared library).
_FUSION_EMITTER_FLAG_RELEASES = ((0, 10), (0, 13))     # [first, last) checked


def _jaxlib_release() -> tuple[int, int] | None:
    try:
        major, minor = metadata.version("jaxlib").split(".")[:2]
        return int(major), int(minor)
    except (metadata.PackageNotFoundError, ValueError):
        return None


def add_flags(*flags: str, env: dict | None = None) -> str:
    """Append `flags` ("--name=value") to `XLA_FLAGS` in `env` (default: os.environ), each
    unless a flag of the same name is already there. Returns the new value."""
    env = os.environ if env is None else env
    current = env.get("XLA_FLAGS", "").split()
    names = {f.split("=", 1)[0] for f in current}
    added = [f for f in flags if f.split("=", 1)[0] not in names]
    value = " ".join(current + added)
    env["XLA_FLAGS"] = value
    return value


def package_flags(release: tuple[int, int] | None = None) -> tuple[str, ...]:
    """The flags `mjx_shm` sets for the installed jaxlib (module docstring)."""
    release = _jaxlib_release() if release is None else release
    first, end = _FUSION_EMITTER_FLAG_RELEASES
    if release is not None and first <= release < end:
        return ("--xla_cpu_use_fusion_emitters=false",)
    return ()


def configure(env: dict | None = None) -> str:
    """Set the package's flags in `env` (default: os.environ); returns `XLA_FLAGS`."""
    return add_flags(*package_flags(), env=env)

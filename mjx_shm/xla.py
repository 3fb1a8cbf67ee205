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
releases it was checked with, and only where no accelerator plugin will start: a GPU or TPU
plugin (jax-cuda*-plugin, discovered through the `jax_plugins` entry points or namespace)
parses `XLA_FLAGS` with its own XLA, which does not know XLA:CPU's flags and aborts the
process (jax-cuda13 0.11.2 on an H100 host did, 2026-12-22). With such a plugin installed
the flag is set only when `JAX_PLATFORMS` names the CPU alone (what a user computing the
gradient refinement on the CPU of a GPU machine sets).
"""

from __future__ import annotations

import importlib.util
import os
import pkgutil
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


def accelerator_plugins() -> bool:
    """Whether a JAX PJRT plugin (GPU, TPU) is installed, found as JAX finds one: the
    `jax_plugins` entry points, or modules of the `jax_plugins` namespace package."""
    try:
        if any(True for _ in metadata.entry_points(group="jax_plugins")):
            return True
    except Exception:                      # a broken distribution's metadata: look further
        pass
    try:
        spec = importlib.util.find_spec("jax_plugins")
    except (ImportError, ValueError):
        return False
    locations = getattr(spec, "submodule_search_locations", None) if spec else None
    return bool(locations) and any(True for _ in pkgutil.iter_modules(locations))


def cpu_only(env: dict) -> bool:
    """Whether `JAX_PLATFORMS` in `env` names the CPU alone."""
    names = [p.strip() for p in env.get("JAX_PLATFORMS", "").split(",") if p.strip()]
    return bool(names) and all(p == "cpu" for p in names)


def package_flags(release: tuple[int, int] | None = None, env: dict | None = None,
                  plugins: bool | None = None) -> tuple[str, ...]:
    """The flags `mjx_shm` sets for the installed jaxlib in `env` (default: os.environ),
    `plugins` whether an accelerator plugin is installed (default: looked up; module
    docstring)."""
    release = _jaxlib_release() if release is None else release
    env = os.environ if env is None else env
    first, end = _FUSION_EMITTER_FLAG_RELEASES
    if release is None or not first <= release < end:
        return ()
    if not cpu_only(env) and (accelerator_plugins() if plugins is None else plugins):
        return ()
    return ("--xla_cpu_use_fusion_emitters=false",)


def configure(env: dict | None = None) -> str:
    """Set the package's flags in `env` (default: os.environ); returns `XLA_FLAGS`."""
    env = os.environ if env is None else env
    return add_flags(*package_flags(env=env), env=env)

"""`mjx-shm` command line: one subcommand per pipeline stage.

Each stage's `commands.py` registers its own subcommands, so this file stays a list.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from mjx_shm.console import gl_message

_COMMAND_MODULES = (
    "mjx_shm.model.commands",      # params, view, render
    "mjx_shm.simulate.commands",   # simulate
    "mjx_shm.response.commands",   # gains
    "mjx_shm.sweep.commands",      # sweep, recover, refine, reference, identify
    "mjx_shm.plot.commands",       # plot, reproduce
    "mjx_shm.comfort.commands",    # comfort
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mjx-shm", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise
            continue
        module.register(sub)
    return parser


def gl_import_error() -> str | None:
    """`gl_message` when MUJOCO_GL is set and `import mujoco` fails because of it (MuJoCo
    loads the backend's library on import: a missing libOSMesa is an AttributeError deep in
    PyOpenGL); None otherwise."""
    backend = os.environ.get("MUJOCO_GL")
    if not backend:
        return None
    try:
        import mujoco  # noqa: F401
    except ModuleNotFoundError as err:
        if err.name == "mujoco":
            return None                    # not installed: not a GL problem
        return gl_message(backend, err)
    except Exception as err:               # PyOpenGL/ctypes errors of every kind
        return gl_message(backend, err)
    return None


def main(argv: list[str] | None = None) -> int:
    problem = gl_import_error()          # before the parser: its modules import mujoco
    if problem is not None:
        print(f"mjx-shm: error: {problem}", file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    try:
        if hasattr(args, "before_jax"):       # e.g. jax.distributed.initialize
            args.before_jax(args)
        _float64_on_cpu()
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, KeyError) as err:
        # User errors (bad YAML key, missing file, ...) end with one clear line, no traceback.
        print(f"mjx-shm {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        # Ctrl-C (130) or SIGTERM (143, sweep): one line, no traceback; a sweep's message
        # says where its saved results are.
        print(f"mjx-shm {args.command}: {err or 'interrupted'}", file=sys.stderr)
        return int(getattr(err, "exit_code", 130))


def _float64_on_cpu() -> None:
    """On CPU-only machines gains and criteria are computed in float64 (the MuJoCo C backend
    simulates in float64 anyway); on a GPU the MJX rollout keeps JAX's float32 default."""
    import jax

    if jax.default_backend() == "cpu":
        jax.config.update("jax_enable_x64", True)


if __name__ == "__main__":
    sys.exit(main())

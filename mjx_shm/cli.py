"""`mjx-shm` command line: one subcommand per pipeline stage.

Each stage's `commands.py` registers its own subcommands, so this file stays a list. The
interrupt handlers are installed before the stages' modules (and JAX, MuJoCo) are imported.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from mjx_shm import __version__, files, interrupt

_COMMAND_MODULES = (
    "mjx_shm.model.commands",      # params, view, render
    "mjx_shm.simulate.commands",   # simulate
    "mjx_shm.response.commands",   # gains
    "mjx_shm.sweep.commands",      # sweep, reference
    "mjx_shm.sweep.identify_step", # identify
    "mjx_shm.plot.commands",       # plot, reproduce
    "mjx_shm.comfort.commands",    # comfort
)

DESCRIPTION = (
    "The simplified seated human model of Wu (TU Delft, 2022) on MuJoCo: shake it on a "
    "seat, measure its seat-to-head gains, tune its 32 joint and contact parameters to "
    "reference gains, and rate ride comfort (ISO 2631-1). `mjx-shm COMMAND --help` lists a "
    "command's options; README.md and docs/ describe them.")


class Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (exit 2), the help named in it."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {files.bounded(message)} (see {self.prog} "
                     f"--help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="mjx-shm", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"mjx-shm {__version__}",
                        help="print the version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                title="commands")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise
            continue
        module.register(sub)
    return parser


# What to do when MUJOCO_GL names a backend whose library is missing (issue 25).
GL_ADVICE = {
    "osmesa": "install OSMesa (`apt-get install libosmesa6`) or use MUJOCO_GL=egl",
    "egl": "install EGL (`apt-get install libegl1`, with a GPU driver for hardware EGL) or "
           "use MUJOCO_GL=osmesa (`apt-get install libosmesa6`)",
    "glfw": "glfw needs a display; use MUJOCO_GL=egl or MUJOCO_GL=osmesa offscreen",
}


def gl_message(backend: str, err: BaseException) -> str:
    """One line: MUJOCO_GL's value, what failed, what to install or set instead."""
    what = f"{type(err).__name__}: {err}".splitlines()[0]
    advice = GL_ADVICE.get(backend.lower(), "use MUJOCO_GL=egl or MUJOCO_GL=osmesa, or unset "
                                             "it (`mjx-shm render` then tries egl, then osmesa)")
    return (f"MUJOCO_GL={backend}: MuJoCo cannot load this OpenGL backend ({what}); {advice}, "
            f"or unset MUJOCO_GL")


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
    """Run one command; its exit status. Errors end with one line on stderr: 2 for refused
    input (a bad key, file, option; a run the machine cannot hold), 1 for a failure of the
    system (a full disk, an unreadable file), 130/143 for SIGINT/SIGTERM.

    Args:
      argv: the arguments (default `sys.argv[1:]`). Given, as by a host process (tests, a
        notebook), the host's signal handlers are back when it returns.
    """
    prog = "mjx-shm"
    with interrupt.handled(restore=argv is not None):
        try:
            problem = gl_import_error()      # before the parser: its modules import mujoco
            if problem is not None:
                print(f"{prog}: error: {problem}", file=sys.stderr)
                return 2
            args = build_parser().parse_args(argv)
            prog = f"mjx-shm {args.command}"
            if hasattr(args, "before_jax"):       # e.g. jax.distributed.initialize
                args.before_jax(args)
            _float64_on_cpu()
            return int(args.func(args) or 0)
        except KeyboardInterrupt as err:
            # Ctrl-C (130) or SIGTERM (143): one line, no traceback; a sweep's message says
            # where its saved results are.
            _say(f"{prog}: {files.one_line(err) or 'interrupted'}")
            return int(getattr(err, "exit_code", 130))
        except (ValueError, FileNotFoundError, KeyError, MemoryError) as err:
            # User errors (bad YAML key, missing file, ...) end with one clear line.
            _say(f"{prog}: error: {files.one_line(err)}")
            return 2
        except OSError as err:                       # a full disk, a permission, ...
            _say(f"{prog}: error: {files.one_line(err)}")
            return 1


def _say(line: str) -> None:
    """One line to stderr; a second interrupt while it is written is dropped."""
    try:
        print(line, file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass


def _float64_on_cpu() -> None:
    """On CPU-only machines gains and criteria are computed in float64 (the MuJoCo C backend
    simulates in float64 anyway); on a GPU the MJX rollout keeps JAX's float32 default."""
    import jax

    if jax.default_backend() == "cpu":
        jax.config.update("jax_enable_x64", True)


if __name__ == "__main__":
    sys.exit(main())

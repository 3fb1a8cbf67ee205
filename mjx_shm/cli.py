"""`mjx-shm` command line: one subcommand per pipeline stage.

Each stage's `commands.py` registers its own subcommands, so this file stays a list. The
interrupt handlers (`mjx_shm.interrupt`) are installed first, before anything heavier than
this file's imports (the stages' modules, YAML, JAX, MuJoCo) is loaded.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# One BLAS thread unless the user says otherwise: the CPU work runs on threads of its own
# (native backend, the linearised model's passes), and OpenBLAS's threads on top of them
# oversubscribe the cores (the linear evaluator's frequency responses ran 2-4x slower with
# them on the 2-core machine, bench/LINEAR.md). Read by OpenBLAS when NumPy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from mjx_shm import __version__, interrupt
from mjx_shm.console import bounded, gl_message, one_line

_COMMAND_MODULES = (
    "mjx_shm.model.commands",      # params, view, render
    "mjx_shm.simulate.commands",   # simulate
    "mjx_shm.response.commands",   # gains
    "mjx_shm.sweep.commands",      # sweep, recover, refine, reference, identify
    "mjx_shm.plot.commands",       # plot, reproduce
    "mjx_shm.comfort.commands",    # comfort
)

DESCRIPTION = (
    "The simplified seated human model of Wu (TU Delft, 2022) on MuJoCo: shake it on a "
    "seat, measure its seat-to-body gains (head, trunk, pelvis), tune its 32 joint and "
    "contact parameters to reference gains, and rate ride comfort (ISO 2631-1). "
    "`mjx-shm COMMAND --help` lists a command's options; README.md and docs/ describe them.")


class Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (exit 2), the help named in it."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {bounded(message)} (see {self.prog} --help)\n")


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
    system (a full disk, an unreadable file), 130/143 for SIGINT/SIGTERM at any instant.

    Args:
      argv: the arguments (default `sys.argv[1:]`). Given, as by a host process (tests, a
        notebook), the host's signal handlers are back when it returns.
    """
    words = sys.argv[1:] if argv is None else list(argv)
    # the command's name for a message before the parser has read it (an early Ctrl-C)
    prog = f"mjx-shm {words[0]}" if words and words[0].isidentifier() else "mjx-shm"
    with interrupt.handled(restore=argv is not None):
        try:
            problem = gl_import_error()      # before the parser: its modules import mujoco
            if problem is not None:
                _say(f"{prog}: error: {problem}")
                return 2
            args = build_parser().parse_args(argv)
            prog = f"mjx-shm {args.command}"
            if hasattr(args, "before_jax"):       # e.g. jax.distributed.initialize
                args.before_jax(args)
            _float64_on_cpu()
            code = int(args.func(args) or 0)
            signum = interrupt.received()
            if signum is not None:   # a library swallowed it in the last instants
                interrupt.acknowledge()
                _say(f"{prog}: interrupted")
                return interrupt.exit_code(signum)
            return code
        except BaseException as err:
            outcome = _outcome(err)
            if outcome is None:
                raise                             # --help, a usage error; or a bug
            code, line = outcome
            _say(f"{prog}: {line}")
            return code


def _outcome(err: BaseException) -> tuple[int, str] | None:
    """(exit status, message) of an error that ends a command with one line; None for
    SystemExit (argparse's own exits) and for errors that are bugs (their traceback)."""
    signum = interrupt.received()
    if isinstance(err, KeyboardInterrupt) or signum is not None:
        interrupt.acknowledge()                   # taken: no more deliveries
        # Ctrl-C (130) or SIGTERM (143), whatever a library made of it: one line; a sweep's
        # message says where its saved results are
        text = one_line(err) if isinstance(err, KeyboardInterrupt) else ""
        code = getattr(err, "exit_code", None) if isinstance(err, KeyboardInterrupt) else None
        return code or interrupt.exit_code(signum), text or "interrupted"
    if isinstance(err, (ValueError, FileNotFoundError, KeyError, MemoryError)):
        return 2, f"error: {one_line(err)}"       # user errors: bad key, missing file, ...
    if isinstance(err, OSError):                  # a full disk, a permission, ...
        return 1, f"error: {one_line(err)}"
    return None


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

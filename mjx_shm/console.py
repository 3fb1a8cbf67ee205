"""The command line's log (the package logger `mjx_shm` to standard error), the bounded
one-line form of its error messages (`one_line`, `short`) and its one-line message when MuJoCo
cannot load the OpenGL backend MUJOCO_GL names (`gl_message`).

The CLI configures the package's own logger, never the root's: a host process (a notebook, a
test runner, a batch system's wrapper) may already have put handlers on the root logger, and
the log must still reach stderr. The handler writes to whatever `sys.stderr` is when a record
is emitted, so a host or test that swaps the stream gets the lines.
"""

from __future__ import annotations

import logging
import os
import reprlib
import sys
from typing import Any

PACKAGE = "mjx_shm"
# wall-clock stamps: a batch job's log then shows where its time went
FORMAT = "%(asctime)s.%(msecs)03d %(message)s"
DATEFMT = "%H:%M:%S"
MAX_VALUE_CHARS = 200           # a value quoted in an error message is cut to this
MAX_MESSAGE_CHARS = 1000        # a whole one-line error message is cut to this

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxdict, _REPR.maxlist, _REPR.maxtuple = 3, 8, 8, 8
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = MAX_VALUE_CHARS


class _StderrHandler(logging.StreamHandler):
    """A StreamHandler bound to the current `sys.stderr` at each record."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):        # StreamHandler.__init__ and setStream assign it
        pass


def log_to_stderr(level: int = logging.INFO) -> logging.Logger:
    """Send the package's log records of `level` and above to stderr (idempotent)."""
    logger = logging.getLogger(PACKAGE)
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter(FORMAT, datefmt=DATEFMT))
        logger.addHandler(handler)
    logger.setLevel(level)
    return logger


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
# --- One-line messages (issue 32: a 613 MB message quoted a YAML value whole). --------

def short(value: Any, limit: int = MAX_VALUE_CHARS) -> str:
    """`repr(value)` of at most `limit` characters (nested containers elided by `reprlib`)."""
    return bounded(_REPR.repr(value), limit)


def bounded(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """`text` on one line (line breaks as spaces) of at most `limit` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def one_line(err: BaseException) -> str:
    """An error as the one line a user reads: an OSError as ``PATH: reason`` (the reason
    without PyArrow's "[errno N]" details), anything else its bounded message."""
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        return bounded(f"{os.fsdecode(err.filename)}: {err.strerror}")
    if isinstance(err, KeyError) and len(err.args) == 1:
        return bounded(str(err.args[0]))
    if isinstance(err, MemoryError):
        return bounded(f"out of memory{f' ({err})' if str(err) else ''}")
    return bounded(str(err))

"""The command line's log (the package logger `mjx_shm` to standard error) and its one-line
message when MuJoCo cannot load the OpenGL backend MUJOCO_GL names (`gl_message`).

The CLI configures the package's own logger, never the root's: a host process (a notebook, a
test runner, a batch system's wrapper) may already have put handlers on the root logger, and
the log must still reach stderr. The handler writes to whatever `sys.stderr` is when a record
is emitted, so a host or test that swaps the stream gets the lines.
"""

from __future__ import annotations

import logging
import sys

PACKAGE = "mjx_shm"
# wall-clock stamps: a batch job's log then shows where its time went
FORMAT = "%(asctime)s.%(msecs)03d %(message)s"
DATEFMT = "%H:%M:%S"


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

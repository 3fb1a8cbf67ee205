"""The command line's log: the package logger `mjx_shm` to standard error.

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

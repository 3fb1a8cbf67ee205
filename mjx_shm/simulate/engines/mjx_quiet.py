"""`mujoco.mjx`, imported without its two stdout lines about MJX's optional Warp backend.

mujoco-mjx prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." on import
when warp-lang is missing. This package never uses MJX's Warp implementation and does not
depend on warp-lang, so those lines are noise in every sweep log, once per worker process.
Other output of the import passes through unchanged.

Layer: engine (`simulate.engines`): imports `mjx_shm.model`, `simulate.physics` and other
engines only.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys

_WARP_NOTICE = re.compile(r"Failed to import (mujoco_)?warp: No module named '?warp")


def _import_mjx():
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        from mujoco import mjx
    for line in captured.getvalue().splitlines():
        if not _WARP_NOTICE.match(line):
            print(line, file=sys.stdout)
    return mjx


mjx = _import_mjx()

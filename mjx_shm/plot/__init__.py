"""Figures and the report of a sweep (thesis Figs 4.4-4.6, 5.1-5.6 and Appendix B).

Public API (imported lazily, so the CLI starts without matplotlib):
  gains_figure, criterion_surface, criterion_history   (figures)
  make_report                                           (report)
"""

from __future__ import annotations

import importlib

_API = {"gains_figure": "figures", "criterion_surface": "figures",
        "criterion_history": "figures", "make_report": "report"}

__all__ = list(_API)


def __getattr__(name: str):
    if name in _API:
        return getattr(importlib.import_module(f"mjx_shm.plot.{_API[name]}"), name)
    raise AttributeError(f"module 'mjx_shm.plot' has no attribute {name!r}")

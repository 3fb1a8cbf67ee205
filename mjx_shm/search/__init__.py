"""The two-parameter grid search: grids (Table 3-5) and the iterative loop (Secs 3.4, 6.1)."""

from mjx_shm.search.grid import Axis, GridError, PairGrid, range_values
from mjx_shm.search.loop import (
    INCUMBENT, PASS_END, EvalResult, Evaluator, NodeCache, NodeRecords, PassSummary,
    SearchResult, SearchSettings, StepResult, choose, node_key, search, search_pair,
)

__all__ = [
    "Axis", "GridError", "PairGrid", "range_values",
    "INCUMBENT", "PASS_END", "EvalResult", "Evaluator", "NodeCache", "NodeRecords",
    "PassSummary", "SearchResult", "SearchSettings", "StepResult", "choose", "node_key",
    "search", "search_pair",
]

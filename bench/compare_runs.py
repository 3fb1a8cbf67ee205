"""Two results folders of the same sweep, compared node by node (e.g. one run with
MJX_SHM_FAST_MATH=1 and one with 0, or two backends).

Plain Python: `python bench/compare_runs.py RESULTS_A RESULTS_B`. Prints one JSON line: nodes
in both (matched by their 32 parameter values and motion), the largest relative difference of
their criterion values, whether each pass chose the same parameter set, and both totals.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm.model import names


def compare(a: Path, b: Path) -> dict:
    na, nb = (pd.read_parquet(Path(p) / "nodes.parquet") for p in (a, b))
    pa, pb = (pd.read_parquet(Path(p) / "passes.parquet").set_index("pass") for p in (a, b))
    # by parameter values, not `key`: the key hashes the evaluator too, and a synthetic
    # reference simulated by each run's own kernel differs between the runs
    cols = list(names.PARAM_NAMES) + ["motion"]
    both = na.drop_duplicates(cols).merge(nb.drop_duplicates(cols), on=cols, suffixes=("_a", "_b"))
    ok = ~(both["diverged_a"] | both["diverged_b"])
    ca, cb = both.loc[ok, "criterion_a"].to_numpy(), both.loc[ok, "criterion_b"].to_numpy()
    rel = np.abs(ca - cb) / np.maximum(np.abs(cb), 1e-12)
    passes = sorted(set(pa.index) & set(pb.index))
    params = list(names.PARAM_NAMES)
    same = {int(p): bool(np.array_equal(pa.loc[p, params].to_numpy(float),
                                        pb.loc[p, params].to_numpy(float))) for p in passes}
    return dict(a=str(a), b=str(b), nodes_a=len(na), nodes_b=len(nb), common=int(ok.sum()),
                diverged_differs=int((both["diverged_a"] != both["diverged_b"]).sum()),
                max_rel_criterion_diff=float(rel.max()) if rel.size else None,
                median_rel_criterion_diff=float(np.median(rel)) if rel.size else None,
                same_chosen_theta=same,
                total_a={int(p): float(pa.loc[p, "total"]) for p in passes},
                total_b={int(p): float(pb.loc[p, "total"]) for p in passes})


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python bench/compare_runs.py RESULTS_A RESULTS_B")
    print(json.dumps(compare(Path(sys.argv[1]), Path(sys.argv[2]))))

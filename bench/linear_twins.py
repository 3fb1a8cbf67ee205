"""The least-squares strategy on linear twins: SYNTHETIC references made by the linearised
model itself at hidden grid nodes, fitted on the linearised model (docs/search.md, "Why a
pre-fit"). It tests the search's landscape, not the model: the truth is an exact zero of the
criterion, so every fit that does not reach it stopped in another basin or too early.

For sweeps/thesis.yaml (32 parameters, its criterion) the hidden sets are those of
`mjx-shm recover --seed 0` (`sweep.recovery.hidden_sets`), the start the sweep's own; the
fits run side by side in batches of the linearised model (this process's threads, or worker
processes with --pool). Variants:

  --starts S           S starts per fit (the start and S - 1 random points, `starts_for`)
  --iterations N, --ftol F
  --prefit             the strategy's default pre-fit (`prefit_starts`, `prefit_iterations`)
                       with the linearised model as its own surrogate

Usage: python bench/linear_twins.py [--sweep sweeps/thesis.yaml] [--sets 0,1,...]
       [--starts 1] [--iterations 30] [--ftol 1e-3] [--prefit] [--pool] [--out DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names
from mjx_shm.response import linear_pool
from mjx_shm.response import table as table_lib
from mjx_shm.search import least_squares as ls
from mjx_shm.search.linear import LinearEvaluator
from mjx_shm.sweep.config import load_config
from mjx_shm.sweep.fitting import GainsProblem, grid_space
from mjx_shm.sweep.recovery import grid_axes, hidden_sets, node_error


def linear_reference(evaluator: LinearEvaluator, theta) -> reference_lib.Reference:
    """A SYNTHETIC reference: the linearised model's gains at `theta` (every motion)."""
    frames = []
    for m, (g, bad) in zip(names.MOTIONS, evaluator.linear_gains(
            [(m, np.asarray(theta)[None]) for m in names.MOTIONS])):
        frames.append(table_lib.gains_to_table(m, g.freqs, g.gain, g.phase_deg, g.coherence,
                                               node_ids=[0], diverged=bad))
    df = pd.concat(frames, ignore_index=True)[["motion", "segment", "dof", "freq_hz", "gain"]]
    return reference_lib.Reference(table=reference_lib.validate_reference(df), synthetic=True,
                                   meta={"note": "SYNTHETIC: linear twin"})


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweep", default="sweeps/thesis.yaml")
    ap.add_argument("--hidden", type=int, default=8)
    ap.add_argument("--sets", default=None, help="comma-separated hidden sets (default all)")
    ap.add_argument("--starts", type=int, default=1)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--ftol", type=float, default=1e-3)
    ap.add_argument("--prefit", action="store_true")
    ap.add_argument("--pool", action="store_true", help="linearise in worker processes")
    ap.add_argument("--out", default="bench/out/linear_twins")
    args = ap.parse_args(argv)

    cfg = load_config(args.sweep)
    settings = dataclasses.replace(cfg.simulation, method="linear",
                                   linear_motions=names.MOTIONS)
    hidden = hidden_sets(cfg, args.hidden, 0)
    sets = [int(s) for s in args.sets.split(",")] if args.sets else list(range(args.hidden))
    start = cfg.start_theta()
    space = grid_space(cfg.pairs)
    motions = tuple(dict.fromkeys(g.motion for g in cfg.pairs))
    crit, g_ref = cfg.criterion.name, cfg.criterion.g_ref
    pool = linear_pool.shared(settings.sim_config()) if args.pool else None
    base_ev = LinearEvaluator(settings, None, criterion=crit, g_ref=g_ref, band_only=False,
                              pool=pool)
    refs = [linear_reference(base_ev, hidden[k]) for k in sets]
    ev = LinearEvaluator(settings, refs[0], criterion=crit, g_ref=g_ref, band_only=True,
                         pool=pool, linearizer=base_ev.linearizer, simulation=base_ev.sim)
    n = len(sets)
    s = 1 if args.prefit else args.starts
    problem = GainsProblem(ev, space, start, refs, np.repeat(np.arange(n), s), motions, crit,
                           g_ref)
    u0 = space.to_u(space.clip_theta(space.free_of(start)))
    st = ls.LeastSquaresSettings(noise_draws=0, starts=s, iterations=args.iterations,
                                 ftol=args.ftol, prefit_starts=16 if args.prefit else 0)
    u_start = np.concatenate([ls.starts_for(space, u0, st) for _ in range(n)])
    t0 = time.perf_counter()
    res = ls.fit(problem, u_start, st, surrogate=problem if args.prefit else None)
    wall = time.perf_counter() - t0
    crit_all = res.criterion.reshape(n, s)
    pick = np.argmin(crit_all, axis=1)
    u_found = res.u.reshape(n, s, -1)[np.arange(n), pick]
    one = GainsProblem(ev, space, start, refs, np.arange(n), motions, crit, g_ref)
    c_truth = one.evaluate(space.to_u(space.free_of(hidden[sets])), np.arange(n)).criterion
    c_start = one.evaluate(np.repeat(u0[None], n, 0), np.arange(n)).criterion
    axes = grid_axes(cfg)
    rows = []
    for i, k in enumerate(sets):
        theta = space.embed(u_found[i], start)
        errs = {p: node_error(axes[p], hidden[k, names.PARAM_INDEX[p]],
                              theta[names.PARAM_INDEX[p]]) for p in space.names}
        gap = (crit_all[i, pick[i]] - c_truth[i]) / (c_start[i] - c_truth[i])
        rows.append({"set": k, "R": float(gap), "criterion": float(crit_all[i, pick[i]]),
                     "criterion_start": float(c_start[i]),
                     "on_node": sum(e == 0 for e in errs.values()),
                     "within_one": sum(abs(e) <= 1 for e in errs.values()),
                     "params": len(errs), "stop": res.stop[i * s + int(pick[i])],
                     "off_by_more": {p: e for p, e in errs.items() if abs(e) > 1},
                     "synthetic": True})
        print(json.dumps(rows[-1]))
    summary = {"what": "linear_twins", "sweep": args.sweep, "sets": sets,
               "starts": s, "prefit": args.prefit, "iterations": args.iterations,
               "ftol": args.ftol, "wall_s": round(wall, 1), "rows": res.n_rows + res.prefit_rows,
               "R_le_0.01": sum(r["R"] <= 0.01 for r in rows), "n": n,
               "machine": platform.processor() or platform.machine(),
               "date": time.strftime("%Y-%m-%d")}
    print(json.dumps(summary))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "linear_twins.jsonl", "a") as f:
        for r in rows:
            f.write(json.dumps(r | {"variant": summary}) + "\n")
    if pool is not None:
        pool.close()
    return summary


if __name__ == "__main__":
    main()

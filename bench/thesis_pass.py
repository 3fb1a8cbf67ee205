"""Wall time of one pass of sweeps/thesis.yaml (16 grids, 40 s records at 1 ms), per schedule.

Plain Python: `python bench/thesis_pass.py --out DIR [--schedules sequential,concurrent]`.
Runs the real evaluator (MJX on a GPU) through `search.loop.search` with one pass; records
the reference synthesis, the compile-and-first-call time, every grid step and the pass end,
and the chosen parameters of each schedule (so the two schedules' results can be compared).
Writes DIR/thesis_pass.json and prints a summary. Compilation happens once, in a warm-up
call before the timed passes, and is reported on its own row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from mjx_shm.model import names
from mjx_shm.search import loop
from mjx_shm.sweep import runner
from mjx_shm.sweep.config import load_config, with_overrides

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sweep", type=Path, default=ROOT / "sweeps" / "thesis.yaml")
    ap.add_argument("--schedules", default="sequential,concurrent")
    ap.add_argument("--duration", type=float, help="override simulation.duration (s)")
    ap.add_argument("--backend", help="override simulation.backend (mjx, fused, ...)")
    ap.add_argument("--ensemble", type=int, help="override simulation.ensemble (records "
                    "per parameter set, docs/signal.md)")
    ap.add_argument("--tag", default="", help="suffix of the output file name")
    ap.add_argument("--rows", default="",
                    help="e.g. 97,128,129,256: time one compiled round of that many rows "
                         "(simulation, then simulation + gains + criterion) before the passes")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    info = dict(device=getattr(dev, "device_kind", str(dev)), jax=jax.__version__,
                xla_flags=os.environ.get("XLA_FLAGS", ""), sweep=str(args.sweep),
                date=time.strftime("%Y-%m-%dT%H:%M:%S"))
    config = with_overrides(load_config(args.sweep), max_passes=1)
    if args.duration:
        config = dataclasses.replace(config, simulation=dataclasses.replace(
            config.simulation, duration=args.duration))
    if args.backend:
        config = dataclasses.replace(config, simulation=dataclasses.replace(
            config.simulation, backend=args.backend))
    if args.ensemble:
        config = dataclasses.replace(config, simulation=dataclasses.replace(
            config.simulation, ensemble=args.ensemble))
    out_file = args.out / f"thesis_pass{args.tag}.json"
    info.update(duration_s=config.simulation.duration, chunk_size=config.simulation.chunk_size,
                ensemble=config.simulation.ensemble,
                nodes=config.n_nodes)
    t0 = time.perf_counter()
    ev = runner.build_default_evaluator(config)    # simulates the SYNTHETIC reference
    info["reference_s"] = time.perf_counter() - t0
    info["backend"] = ev.sim.backend
    t0 = time.perf_counter()                       # compile: one warm-up batch
    ev.evaluate_many([(m, config.start_theta()[None]) for m in names.MOTIONS])
    info["warm_call_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ev.evaluate_many([(m, config.start_theta()[None] * 1.01) for m in names.MOTIONS])
    info["one_batch_s"] = time.perf_counter() - t0   # a compiled call: one 43 s simulation
    if args.rows and ev.sim.backend == "mujoco":
        print("--rows needs a batched backend (mjx, fused)", flush=True)
    elif args.rows:
        # Where a round's time goes: the simulation alone against the whole evaluation.
        rng = np.random.default_rng(0)
        info["rows"] = []
        for n in (int(x) for x in args.rows.split(",")):
            th = config.start_theta()[None] * rng.uniform(0.9, 1.1, (n, 1))
            which = np.arange(n) % 3
            reqs = [(m, th[which == i]) for i, m in enumerate(names.MOTIONS)]
            t0 = time.perf_counter()
            ev.sim.run_many(reqs)
            t_sim = time.perf_counter() - t0
            t0 = time.perf_counter()
            ev.evaluate_many(reqs)
            t_eval = time.perf_counter() - t0
            t0 = time.perf_counter()
            ev.evaluate_many(reqs)
            info["rows"].append(dict(rows=n, simulate_s=t_sim, evaluate_first_s=t_eval,
                                     evaluate_s=time.perf_counter() - t0))
            print(json.dumps(info["rows"][-1]), flush=True)
    runs = {}
    for schedule in args.schedules.split(","):
        settings = dataclasses.replace(config.loop, schedule=schedule)
        steps = []
        t_start = time.perf_counter()

        def on_step(res, steps=steps, t_start=t_start, schedule=schedule):
            steps.append(dict(step=res.step, pair=res.grid.label, motion=res.grid.motion,
                              nodes=res.grid.size + 1, t_s=time.perf_counter() - t_start,
                              criterion=res.criterion_after))
            # partial results survive a run cut off at its time limit
            out_file.write_text(json.dumps(
                info | {"runs": runs | {schedule: {"partial": True, "steps": steps}}}, indent=1))

        res = loop.search(ev, config.start_theta(), config.pairs, settings,
                          on_grid_done=on_step, progress=False)
        wall = time.perf_counter() - t_start
        runs[schedule] = dict(wall_s=wall, steps=steps, n_evaluated=res.n_evaluated,
                              criteria=res.passes[-1].criteria, total=res.passes[-1].total,
                              start_total=res.passes[0].total,
                              theta=dict(zip(names.PARAM_NAMES, map(float, res.theta))))
        print(json.dumps({"schedule": schedule, "wall_s": round(wall, 1),
                          "total": res.passes[-1].total, "evaluated": res.n_evaluated}),
              flush=True)
        out_file.write_text(json.dumps(info | {"runs": runs}, indent=1))
    if {"sequential", "concurrent"} <= set(runs):
        a, b = (np.array(list(runs[s]["theta"].values())) for s in ("sequential", "concurrent"))
        diff = {n: (x, y) for n, x, y in zip(names.PARAM_NAMES, a, b) if x != y}
        info["schedules_differ_in"] = diff
        print("parameters where the schedules differ:", diff or "none")
    out_file.write_text(json.dumps(info | {"runs": runs}, indent=1))
    print(json.dumps({k: v for k, v in info.items() if k != "schedules_differ_in"}))


if __name__ == "__main__":
    main()

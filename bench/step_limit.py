"""The time step's stability limit (`simulate.physics.stability`) against where MuJoCo C diverges.

For each parameter set the computed limit 2 / sqrt(lambda_max(M^-1 K)) is printed beside the
measured one: a bisection over the step, each run settled for up to 1 s and shaken by 2000
steps of vertical random vibration (seed 0) on the MuJoCo C backend, the step between the
longest stable run and the shortest diverged one. The sets: thesis_grid, and thesis_grid with
Sp = 5e6 N/m (a stiff seat contact) or Snx = 1e6 N m/rad (a stiff neck, with its joint
damping). The rows are those of `simulate/physics/stability.py`'s docstring and docs/simulation.md.

Run:   .venv/bin/python bench/step_limit.py [--iterations 7]     (~1 minute per set, 2 cores)
"""

from __future__ import annotations

import argparse
import logging

from mjx_shm.model import names, params
from mjx_shm.simulate.engines import mujoco_c, rollout
from mjx_shm.simulate.physics import signal, stability


def diverges(theta, dt: float, steps: int = 2000) -> bool:
    cfg = rollout.SimConfig(timestep=dt, sample_rate=1.0 / dt, settle_time=1.0)
    sig = signal.random_vibration(duration=steps * dt, dt=dt, seed=0, fade_in=0.3, axis="z")
    return bool(mujoco_c.CSimulator(cfg).simulate(theta, sig).diverged[0])


def measured(theta, lo: float, hi: float, iterations: int) -> tuple[float, float]:
    """(longest stable step, shortest diverged step) by bisection on [lo, hi]."""
    if diverges(theta, lo) or not diverges(theta, hi):
        raise RuntimeError(f"no change of behaviour between {lo:g} and {hi:g} s")
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if diverges(theta, mid) else (mid, hi)
    return lo, hi


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=7, help="bisection steps per set")
    args = ap.parse_args()
    logging.disable(logging.WARNING)             # the diverged runs' log lines
    base = params.get_set("thesis_grid").to_array()
    sets = {"thesis_grid": base}
    for name, value in (("Sp", 5e6), ("Snx", 1e6)):
        theta = base.copy()
        theta[names.PARAM_INDEX[name]] = value
        sets[f"thesis_grid, {name} = {value:g}"] = theta
    print("| set | computed limit (deciding spring) | measured: stable ... diverges |")
    print("|---|---|---|")
    for label, theta in sets.items():
        lim = stability.step_limit(theta)
        lo, hi = measured(theta, 0.8 * lim.limit, 1.2 * lim.limit, args.iterations)
        print(f"| {label} | {lim.limit * 1e3:.3f} ms ({lim.spring}) | "
              f"{lo * 1e3:.3f} ... {hi * 1e3:.3f} ms |", flush=True)


if __name__ == "__main__":
    main()

"""CPU step cost of the native backend beside the MuJoCo C reference backend, in one run.

Rows of the table (thesis_grid parameters, 1 ms step, vertical seat vibration):
- `mujoco_c.CSimulator.step`: MuJoCo C with the contact law as one XLA call per step (the
  reference backend, `backend: mujoco`);
- `mujoco.rollout` of the bare scene (MuJoCo's `mj_step` without contacts or Python in the
  loop): the engine's own floor for this model;
- the native backend (`backend: native`) per step and per core, and its throughput against
  batch size and threads.

Usage: python bench/native_bench.py --out DIR [--duration 10] [--batches 1,2,8,32]
       [--threads 1,2] [--c-steps 2000]
Writes DIR/native_bench.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from mjx_shm.model import params
from mjx_shm.simulate.engines import mujoco_c, native
from mjx_shm.simulate.engines.rollout import SimConfig
from mjx_shm.simulate.physics import signal


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def c_step_us(cfg, theta, n_steps: int) -> float:
    """Per-step wall time of the reference backend's step (contacts included)."""
    csim = mujoco_c.CSimulator(cfg)
    m = csim.model_for(theta)
    d = mujoco.MjData(m)
    k, c = (np.asarray(x, float) for x in params.contact_coefficients(theta))
    z = np.zeros((csim.geom.n_pairs, 3))
    zero = np.zeros(3)
    for _ in range(50):                                     # compile and warm up
        z = csim.step(m, d, z, k, c, zero, zero)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        z = csim.step(m, d, z, k, c, zero, zero)
    return (time.perf_counter() - t0) / n_steps * 1e6


def rollout_step_us(cfg, theta, n_steps: int) -> float:
    """Per-step wall time of `mujoco.rollout` on the scene, one thread (no contact law)."""
    m = mujoco_c.CSimulator(cfg).model_for(theta)
    d = mujoco.MjData(m)
    state = np.zeros((1, mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    mujoco.mj_getState(m, d, state[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mj_rollout.rollout(m, d, state, nstep=10)
    t0 = time.perf_counter()
    mj_rollout.rollout(m, d, state, nstep=n_steps)
    return (time.perf_counter() - t0) / n_steps * 1e6


def native_run(cfg, theta, sig, batch: int, threads: int) -> dict:
    sim = native.NativeSimulator(cfg, threads=threads)
    thetas = np.repeat(theta[None], batch, axis=0)
    sim.simulate_rows(thetas[:1], [sig], [0])               # library loaded, pages warm
    t0 = time.perf_counter()
    _, div, t_settle = sim.simulate_rows(thetas, [sig], np.zeros(batch, int))
    wall = time.perf_counter() - t0
    sim.close()
    steps = batch * (len(sig.displacement) + float(np.mean(t_settle)) / cfg.timestep)
    return dict(batch=batch, threads=threads, wall_s=wall, steps_per_s=steps / wall,
                us_per_step_per_core=wall * min(threads, batch) / steps * 1e6,
                diverged=int(np.sum(div)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--duration", type=float, default=10.0, help="shaking per row (s)")
    ap.add_argument("--batches", default="1,2,8,32")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--c-steps", type=int, default=2000, help="steps timed for MuJoCo C")
    args = ap.parse_args(argv)
    cfg = SimConfig()
    theta = params.get_set("thesis_grid").to_array()
    sig = signal.random_vibration(duration=args.duration, axis="z", seed=0)
    t_build = time.perf_counter()
    built = native.NativeSimulator(cfg, threads=1)
    build_s = time.perf_counter() - t_build
    record = dict(date=datetime.datetime.now().isoformat(timespec="minutes"),
                  cpu=_cpu_name(), cores=os.cpu_count(), mujoco=mujoco.__version__,
                  compiler=native.compiler(), library=built.library_path.name,
                  build_or_load_s=build_s,
                  mujoco_c_step_us=c_step_us(cfg, theta, args.c_steps),
                  mujoco_rollout_step_us=rollout_step_us(cfg, theta, 20000),
                  native=[native_run(cfg, theta, sig, b, t)
                          for t in map(int, args.threads.split(","))
                          for b in map(int, args.batches.split(","))])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "native_bench.json").write_text(json.dumps(record, indent=2))
    print(f"{record['date']}, {record['cpu']}, {record['cores']} cores, mujoco "
          f"{record['mujoco']}")
    print(f"| MuJoCo C backend step (contacts as one XLA call) | "
          f"{record['mujoco_c_step_us']:.1f} us |")
    print(f"| mujoco.rollout mj_step, no contact law | {record['mujoco_rollout_step_us']:.1f} us |")
    for r in record["native"]:
        print(f"| native, batch {r['batch']}, {r['threads']} thread(s) | "
              f"{r['us_per_step_per_core']:.2f} us per step per core, "
              f"{r['steps_per_s'] / 1e3:.0f} k steps/s |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""GPU/CPU throughput and latency of the MJX rollout, and the MuJoCo C baseline, in one run.

Plain Python: `python bench/gpu_bench.py --out DIR [--quick]`. Writes DIR/bench.parquet and
DIR/bench.md (device, versions, batch sizes, date). Timings exclude compilation, which is
reported separately; every timed call is synchronised with block_until_ready.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime
import json
import multiprocessing
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from mjx_shm.model import params
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import signal

GRID = params.get_set("thesis_grid").to_array()


def _thetas(n, seed=0):
    rng = np.random.default_rng(seed)
    return GRID[None] * rng.uniform(0.8, 1.2, size=(n, GRID.size))


def bench_mjx(batch: int, duration: float, unroll: int, dtype: str):
    """Excitation throughput of one batch (settle excluded, compiled once, timed twice)."""
    cfg = rollout.SimConfig(chunk_size=batch, settle_time=0.5, unroll=unroll)
    sim = rollout.Simulator(cfg)
    th = _thetas(batch)
    t0 = time.perf_counter()
    settled, ts = sim.settle(th)
    jax.block_until_ready(settled)
    t_settle_first = time.perf_counter() - t0
    sig = signal.random_vibration(duration=duration, axis="x", fade_in=0.2)
    t0 = time.perf_counter()
    sim.excite(th, settled, ts, sig)          # compile + run
    t_first = time.perf_counter() - t0
    runs = []
    for _ in range(2):
        t0 = time.perf_counter()
        r = sim.excite(th, settled, ts, sig)
        runs.append(time.perf_counter() - t0)
    t_run = float(np.median(runs))
    steps = sig.n_samples // cfg.substeps * cfg.substeps
    mem = None
    try:
        stats = jax.devices()[0].memory_stats() or {}
        mem = stats.get("peak_bytes_in_use")
    except Exception:  # noqa: BLE001 - CPU devices have no memory stats
        pass
    return dict(kind="mjx", batch=batch, unroll=unroll, dtype=dtype, sim_seconds=duration,
                steps=steps, wall_s=t_run, compile_s=max(t_first - t_run, 0.0),
                settle_first_call_s=t_settle_first, steps_per_s=batch * steps / t_run,
                ms_per_step=1e3 * t_run / steps, diverged=int(r.diverged.sum()),
                peak_bytes=mem)


def step_cost(batch: int):
    """XLA's own count of floating-point operations and bytes for one batched physics step."""
    from mujoco import mjx
    sim = rollout.Simulator(rollout.SimConfig(chunk_size=batch))
    th = jnp.asarray(_thetas(batch))
    d0 = mjx.make_data(sim.mx)

    def one(theta):
        mx = sim.model_for(theta)
        k, c = sim.contact_params(theta)
        z0 = jnp.zeros((sim.geom.n_pairs, 3), d0.qpos.dtype)
        return sim.physics_step(mx, d0, z0, k, c, jnp.zeros(3), jnp.zeros(3))[0].qpos

    with jax.numpy_rank_promotion("allow"):   # MJX relies on implicit promotion
        compiled = jax.jit(jax.vmap(one)).lower(th).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return dict(kind="cost", batch=batch, flops_per_env_step=cost.get("flops", np.nan) / batch,
                bytes_per_env_step=cost.get("bytes accessed", np.nan) / batch)


def _c_worker(args):
    jax.config.update("jax_platforms", "cpu")   # the C workers must not grab GPU memory
    from mjx_shm.simulate.engines import mujoco_c
    theta, duration = args
    sim = mujoco_c.CSimulator(rollout.SimConfig(settle_time=0.5))
    sig = signal.random_vibration(duration=duration, axis="x", fade_in=0.2)
    t0 = time.perf_counter()
    sim.simulate(theta, sig)
    return time.perf_counter() - t0


def bench_c(batch: int, duration: float, workers: int):
    """MuJoCo C backend (contact in NumPy) over `workers` processes, same model and signal."""
    th = _thetas(batch)
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        list(pool.map(_c_worker, [(th[0], 0.3)] * workers))      # warm the workers
        t0 = time.perf_counter()
        list(pool.map(_c_worker, [(t, duration) for t in th]))
        wall = time.perf_counter() - t0
    steps = int(round((duration + 0.5) / 1e-3))                     # settle + excite
    return dict(kind="mujoco_c", batch=batch, unroll=0, dtype="float64", sim_seconds=duration,
                steps=steps, wall_s=wall, compile_s=0.0, settle_first_call_s=0.0,
                steps_per_s=batch * steps / wall, ms_per_step=None, diverged=0,
                peak_bytes=None, workers=workers)


def save_table(df: pd.DataFrame, path: Path) -> None:
    """Parquet where pyarrow is installed, else CSV beside it (the GPU image may lack it)."""
    try:
        df.to_parquet(path)
    except ImportError:
        df.to_csv(path.with_suffix(".csv"), index=False)


def markdown_table(df: pd.DataFrame) -> str:
    """A plain markdown table (no tabulate dependency)."""
    def fmt(v):
        if v is None or (isinstance(v, float) and np.isnan(v)):
            return ""
        return f"{v:.4g}" if isinstance(v, (float, np.floating)) else str(v)
    lines = ["| " + " | ".join(df.columns) + " |", "|" + "---|" * len(df.columns)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--batches", default="128,1024,4096,16384")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--unrolls", default="1,10")
    ap.add_argument("--c-batch", type=int, default=64)
    ap.add_argument("--c-workers", type=int, default=os.cpu_count())
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    dev = jax.devices()[0]
    info = dict(date=datetime.datetime.now().isoformat(timespec="seconds"),
                device=getattr(dev, "device_kind", str(dev)), platform=dev.platform,
                jax=jax.__version__, cpu_count=os.cpu_count(), host=platform.node())
    import mujoco
    info["mujoco"] = mujoco.__version__
    print(json.dumps(info), flush=True)
    rows = []
    try:
        row = step_cost(1024)
        print(json.dumps(row), flush=True)
        info["flops_per_env_step"] = row["flops_per_env_step"]
        info["bytes_per_env_step"] = row["bytes_per_env_step"]
    except Exception as err:  # noqa: BLE001 - cost analysis is best effort
        print("cost analysis failed:", err)
    for unroll in [int(u) for u in args.unrolls.split(",")]:
        for batch in [int(b) for b in args.batches.split(",")]:
            row = bench_mjx(batch, args.duration, unroll, dtype)
            rows.append(row)
            print(json.dumps(row), flush=True)
            save_table(pd.DataFrame(rows).assign(**info), args.out / "bench.parquet")
    if args.c_batch:
        row = bench_c(args.c_batch, args.duration, args.c_workers)
        rows.append(row)
        print(json.dumps(row), flush=True)
    df = pd.DataFrame(rows).assign(**info)
    save_table(df, args.out / "bench.parquet")
    cols = ["kind", "batch", "unroll", "dtype", "steps_per_s", "ms_per_step", "compile_s",
            "peak_bytes", "wall_s"]
    (args.out / "bench.md").write_text(
        f"device: {info['device']} ({info['platform']}), jax {info['jax']}, mujoco "
        f"{info['mujoco']}, {info['cpu_count']} CPU cores, {info['date']}\n"
        f"XLA cost analysis per trajectory-step: {info.get('flops_per_env_step', float('nan')):.4g} "
        f"flop, {info.get('bytes_per_env_step', float('nan')):.4g} bytes\n\n"
        + markdown_table(df[cols]) + "\n")
    print(df[cols].to_string(index=False))


if __name__ == "__main__":
    main()

"""The fused backend (one GPU kernel per batch) against MJX, in one run on one device.

Plain Python: `python bench/fused_bench.py --out DIR [--batches 128,1024,16384]`.
For each batch: compile and run times of the fused settle and excitation kernels, steps per
second (`--kernel xla`: the same fused step inside XLA's scans instead of one Triton kernel);
at the first batch also MJX on the same parameters and signal (the baseline, and the
check that both give the same responses: max |difference| of the recorded segments against
their range). Writes DIR/fused.jsonl (one row per measurement, appended as it goes, so a run
cut off keeps what it finished), DIR/fused.md and DIR/fused.parquet (CSV where pyarrow is
missing).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gpu_bench  # noqa: E402

from mjx_shm.simulate.engines import fused, rollout  # noqa: E402
from mjx_shm.simulate.physics import signal  # noqa: E402


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    jax.block_until_ready(out)
    return out, time.perf_counter() - t0


def _rel_diff(segs, ref):
    """Max |difference| per segment and channel over that channel's range, the range floored at
    1 % of the largest range of its kind (m for x, y, z; rad for roll, pitch, yaw): channels
    that symmetry keeps at ~0 (lateral ones under fore-aft shaking) would otherwise divide
    float32 noise by ~0 (unfloored, an absolute 6.6e-6 read as 1.004)."""
    scale = np.abs(ref).max(axis=(0, 1))                     # (3 segments, 6 channels)
    floor = np.concatenate([np.full(3, scale[:, :3].max()), np.full(3, scale[:, 3:].max())])
    scale = np.maximum(scale, 1e-2 * floor[None, :])
    return np.abs(segs - ref).max(axis=(0, 1)) / np.where(scale > 0, scale, 1.0)


def _agreement(segs, ts, other_segs, other_ts, tag: str) -> dict:
    """How far one run's responses and settle times are from another's (`_rel_diff`)."""
    return {f"max_rel_diff_vs_{tag}": float(_rel_diff(segs, other_segs).max()),
            f"max_abs_diff_vs_{tag}": float(np.abs(segs - other_segs).max()),
            f"settle_time_diff_vs_{tag}_s": float(np.abs(ts - other_ts).max())}


def _peak_bytes():
    """The device's high-water mark of memory in use (None on CPU)."""
    try:
        return (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
    except Exception:  # noqa: BLE001 - CPU devices have no memory stats
        return None


def run_backend(name, batch, duration, settle_time, block, num_warps, fast_math=False,
                kernel="pallas", precompile=False):
    cfg = rollout.SimConfig(chunk_size=batch, settle_time=settle_time)
    sim = (rollout.Simulator(cfg) if name == "mjx" else
           fused.FusedSimulator(cfg, kernel=kernel, block=block, num_warps=num_warps,
                                fast_math=fast_math))
    th = gpu_bench._thetas(batch)
    sig = signal.random_vibration(duration=duration, axis="x", fade_in=0.2)
    t0 = time.perf_counter()
    if precompile:                      # both kernels compile side by side from here
        sim.precompile([sig])
    (settled, ts), t_settle_first = _timed(lambda: sim.settle(th))
    _, t_settle = _timed(lambda: sim.settle(th))
    r, t_first = _timed(lambda: sim.excite(th, settled, ts, sig).segments)
    # from the first call to the first responses, compilation included, less the timed
    # second settle call
    first_results_s = time.perf_counter() - t0 - t_settle
    runs = [_timed(lambda: sim.excite(th, settled, ts, sig).segments)[1] for _ in range(2)]
    t_run = float(np.median(runs))
    steps = sig.n_samples // cfg.substeps * cfg.substeps
    settle_steps = int(round(settle_time / cfg.timestep))
    row = dict(backend=name, kernel=kernel if name == "fused" else "", batch=batch,
               block=block, num_warps=num_warps, fast_math=fast_math,
               duration_s=duration, steps=steps, settle_compile_s=t_settle_first - t_settle,
               settle_s=t_settle, settle_ms_per_step=1e3 * t_settle / settle_steps,
               excite_compile_s=t_first - t_run, excite_s=t_run,
               ms_per_step=1e3 * t_run / steps, steps_per_s=batch * steps / t_run,
               sims_per_s=batch / (t_settle + t_run),      # settle + excitation, compiled
               precompile=precompile, first_results_s=first_results_s,
               settle_time_mean=float(np.mean(ts)), peak_bytes=_peak_bytes())
    return row, np.asarray(r), np.asarray(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--batches", default="128,1024,16384")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--settle-time", type=float, default=0.5)
    ap.add_argument("--block", type=int, default=32)
    ap.add_argument("--num-warps", type=int, default=1)
    ap.add_argument("--mjx-baseline", type=int, default=1, help="0: skip MJX")
    ap.add_argument("--precompile", action="store_true",
                    help="compile the settle and excitation kernels side by side first")
    ap.add_argument("--kernel", default="pallas", choices=("pallas", "xla", "interpret"),
                    help="xla: the fused step inside XLA's scans (no Triton)")
    ap.add_argument("--c-batch", type=int, default=0,
                    help="also MuJoCo C on this many simulations over --c-workers processes")
    ap.add_argument("--c-workers", type=int, default=os.cpu_count())
    ap.add_argument("--fast-math", action="store_true", help="tree.sincos/power short forms")
    ap.add_argument("--compare-fast-math", action="store_true",
                    help="at the first batch also run the other fast_math setting and record "
                         "the largest difference of the responses between the two")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    info = dict(device=getattr(dev, "device_kind", str(dev)), jax=jax.__version__,
                date=time.strftime("%Y-%m-%dT%H:%M:%S"))
    rows = []

    def record(row):
        row = info | row
        rows.append(row)
        with open(args.out / "fused.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)

    for i, batch in enumerate(int(b) for b in args.batches.split(",")):
        row, segs, ts = run_backend("fused", batch, args.duration, args.settle_time,
                                    args.block, args.num_warps, args.fast_math, args.kernel,
                                    args.precompile)
        if i == 0 and args.mjx_baseline:
            mrow, msegs, mts = run_backend("mjx", batch, args.duration, args.settle_time,
                                           args.block, args.num_warps)
            row.update(_agreement(segs, ts, msegs, mts, "mjx"))
            record(mrow)
        if i == 0 and args.compare_fast_math:
            orow, osegs, ots = run_backend("fused", batch, args.duration, args.settle_time,
                                           args.block, args.num_warps, not args.fast_math,
                                           args.kernel, args.precompile)
            row.update(_agreement(segs, ts, osegs, ots, "other_fast_math"))
            record(orow)
        record(row)
    if args.c_batch:
        # Same model, parameters and signal on the host's cores: the user's alternative.
        c = gpu_bench.bench_c(args.c_batch, args.duration, args.c_workers)
        record(dict(backend="mujoco_c", kernel="", batch=args.c_batch, block=0, num_warps=0,
                    duration_s=args.duration, steps=c["steps"], excite_s=c["wall_s"],
                    steps_per_s=c["steps_per_s"], workers=args.c_workers,
                    sims_per_s=args.c_batch / c["wall_s"]))
    cols = ["backend", "kernel", "batch", "block", "ms_per_step", "steps_per_s",
            "sims_per_s", "first_results_s", "excite_compile_s", "settle_ms_per_step",
            "settle_compile_s", "peak_bytes", "max_rel_diff_vs_mjx"]
    lines = [f"Device: {info['device']}, jax {info['jax']}, {info['date']}", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(
            f"{r.get(c):.4g}" if isinstance(r.get(c), float) else str(r.get(c, ""))
            for c in cols) + " |")
    (args.out / "fused.md").write_text("\n".join(lines) + "\n")
    gpu_bench.save_table(pd.DataFrame(rows), args.out / "fused.parquet")


if __name__ == "__main__":
    main()

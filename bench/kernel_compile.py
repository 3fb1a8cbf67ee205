"""Compile time of the fused Pallas kernel against the size of its loop body (GPU).

Plain Python: `python bench/kernel_compile.py --out DIR [--pieces kin,vel,dynamics,solve,full]
[--variants exact,fast] [--timeout 60]`.
Why: on one H100 (2026-12-13) the settle kernel of `simulate/engines/kernel.py` (one
12,199-operation physics step inside a loop, one load or store per state entry) had not
finished compiling after 185 s; the kernels now read and write packed rows
(bench/FINDINGS.md, "Why the fused kernels read and write packed rows").
Each piece below is a prefix of the step (kinematics; + velocities; + mass matrix and bias;
+ the L^T D L solve; the full step with contacts and integration) in a 10-step loop of one
block of 32 rows, in the kernels' packed layout (one load, one store), compiled in its own
process under a time limit (a piece that runs out is recorded as timed out), so the scaling
of Triton's compile time with the operation count shows where to cut. Each piece is
compiled with the GPU's library sin/cos/pow ("exact") and with `tree.sincos`/`tree.power`'s
short forms ("fast": the accurate library routines are
large and inlined at every call). Records operations per step, lowering and compile seconds
and ms per step of the compiled loop. Writes DIR/compile.jsonl.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

PIECES = ("kin", "vel", "dynamics", "solve", "full")


def _piece_fn(sim, piece):
    """(q, v) tuples -> (q, v) tuples through a prefix of the step; outputs folded into v[0]
    so nothing is dead code."""
    from mjx_shm.simulate.physics import tree

    tm = sim.tree
    theta = tuple(1000.0 + 0.0 * i for i in range(32))
    stiff, damp = sim.joint_params(theta)
    k, c = theta[:7], theta[7:14]

    def fold(q, v, outs):
        acc = 0.0
        for x in outs:
            acc = tree._add(acc, x)
        return q, (v[0] + 1e-12 * acc,) + tuple(v[1:])

    def fn(q, v):
        kin = tree.kinematics(tm, q)
        if piece == "kin":
            return fold(q, v, [x for b in tm.bodies for x in kin.xpos[b]])
        vel, acc = tree.velocities(tm, kin, v)
        if piece == "vel":
            return fold(q, v, [x for b in tm.bodies for s in vel[b] + acc[b] for x in s])
        if piece == "full":
            w = sim._contact_wrenches(kin, vel, k, c, (0.0,) * 3, (0.0,) * 3)
            return tree.euler_step(tm, q, v, stiff, damp, w, kin=kin, vel_acc=(vel, acc))
        mass, force = tree.generalized_forces(tm, kin, vel, acc, {})
        if piece == "dynamics":
            return fold(q, v, list(mass.values()) + list(force))
        return fold(q, v, tree.solve_tree(tm, mass, force))

    return fn


def _worker(piece, steps, out, fast_math):
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.experimental import pallas as pl

    from mjx_shm.simulate.engines import fused, kernel, rollout

    sim = fused.FusedSimulator(rollout.SimConfig(), kernel="xla", fast_math=fast_math)
    fn = _piece_fn(sim, piece)
    nq, nv = sim.tree.nq, sim.tree.nv
    n_ops = len(jax.make_jaxpr(lambda q, v: fn(tuple(q[i] for i in range(nq)),
                                               tuple(v[i] for i in range(nv))))(
        jnp.zeros(nq), jnp.zeros(nv)).eqns)

    def kern(in_ref, out_ref):          # the kernels' packed layout: one load, one store
        cols = kernel._unpack(in_ref)
        q, v = jax.lax.fori_loop(0, steps, lambda _, c: fn(*c),
                                 (cols[:nq], cols[32:32 + nv]))
        out_ref[...] = kernel._pack(q + v, 64)

    block = 32
    spec = pl.BlockSpec((block, 64), lambda b: (b, 0))
    call = jax.jit(lambda x: pl.pallas_call(
        kern, grid=(1,), in_specs=[spec], out_specs=spec,
        out_shape=jax.ShapeDtypeStruct((block, 64), jnp.float32),
        compiler_params=kernel._compiler_params(1))(x))
    x0 = jnp.zeros((block, 64), jnp.float32).at[:, :nq].set(
        jnp.asarray(sim.mj_model.qpos0, jnp.float32)[None, :])
    t0 = time.perf_counter()
    lowered = call.lower(x0)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(x0))
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(x0))
    t4 = time.perf_counter()
    dev = jax.devices()[0]
    row = dict(piece=piece, fast_math=fast_math, ops_per_step=n_ops, steps=steps,
               lower_s=t1 - t0,
               compile_s=t2 - t1, first_run_s=t3 - t2, ms_per_step=1e3 * (t4 - t3) / steps,
               device=getattr(dev, "device_kind", str(dev)), jax=jax.__version__,
               finite=bool(np.all(np.isfinite(np.asarray(compiled(x0))))))
    with open(out, "a") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps(row), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--pieces", default=",".join(PIECES))
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per piece")
    ap.add_argument("--variants", default="exact,fast",
                    help="exact: library sin/cos/pow; fast: tree.sincos/power's short forms")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--fast", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / "compile.jsonl"
    if args.worker:
        _worker(args.worker, args.steps, out, args.fast)
        return
    runs = [(p, v) for p in args.pieces.split(",") for v in args.variants.split(",")]
    for piece, variant in runs:
        if piece not in PIECES or variant not in ("exact", "fast"):
            raise SystemExit(f"unknown piece {piece!r} or variant {variant!r}: use "
                             f"{', '.join(PIECES)} and exact, fast")
        cmd = [sys.executable, __file__, "--out", str(args.out), "--steps", str(args.steps),
               "--worker", piece] + (["--fast"] if variant == "fast" else [])
        t0 = time.perf_counter()
        try:
            subprocess.run(cmd, timeout=args.timeout, check=False)
        except subprocess.TimeoutExpired:
            row = dict(piece=piece, fast_math=variant == "fast",
                       timed_out_after_s=time.perf_counter() - t0)
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()

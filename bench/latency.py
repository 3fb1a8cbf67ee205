"""Per-step latency of the MJX excitation at small batch under several XLA settings.

Plain Python: `python bench/latency.py --out DIR [--batches 128,4096] [--variants ...]`.
Each variant runs in its own process, because XLA reads `XLA_FLAGS` once at start-up. For
every variant and batch it records ms per batched physics step (median of two timed runs after
a compiling run), compile time and, for the first batch, the kernels XLA launches per physics
step (top-level instructions of the scan body in the optimised HLO: each is one launch).
Results: DIR/latency.jsonl (one JSON object per row) and DIR/latency.md.

Why: a thesis grid has 50-150 nodes, so one grid step is latency-bound (bench/FINDINGS.md,
"MJX on a GPU is launch-bound").
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

# Command buffers (CUDA graphs) for the whole scan: WHILE and CONDITIONAL put the loop itself
# on the device, so the host launches one graph per call instead of each kernel of each step.
_CMD_ALL = ("FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION,WHILE,CONDITIONAL")
VARIANTS = {
    "default": "",
    "cmdbuf_while": f"--xla_gpu_enable_command_buffer={_CMD_ALL} --xla_gpu_graph_min_graph_size=1",
    "cmdbuf_none": "--xla_gpu_enable_command_buffer=",
}

# HLO opcodes that launch nothing on their own.
_FREE = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant", "after-all",
         "opt-barrier", "partition-id", "replica-id"}


def scan_body_kernels(hlo_text: str) -> dict:
    """Opcode counts of the largest while-loop body in an optimised HLO module (the scan over
    physics steps), launch-free opcodes excluded."""
    comps, name = {}, None
    for line in hlo_text.splitlines():
        m = re.match(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s+\(.*\)\s*->.*\{\s*$", line)
        if m:
            name = m.group(1)
            comps[name] = []
            continue
        if name is not None and "=" in line:
            op = re.search(r"=\s*[^=]*?\s([a-z][\w\-]*)\(", line)
            if op:
                comps[name].append(op.group(1))
    bodies = set(re.findall(r"body=%?([\w.\-]+)", hlo_text))
    if not bodies:
        return {}
    body = max(bodies, key=lambda b: len(comps.get(b, [])))
    counts = collections.Counter(op for op in comps.get(body, []) if op not in _FREE)
    return {"body": body, "launches": int(sum(counts.values())), "by_opcode": dict(counts)}


def _worker(args):
    import jax
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import gpu_bench
    from mjx_shm.simulate.engines import rollout
    from mjx_shm.simulate.physics import signal

    dev = jax.devices()[0]
    out = Path(args.out)
    for i, batch in enumerate(int(b) for b in args.batches.split(",")):
        row = gpu_bench.bench_mjx(batch, args.duration, args.unroll, "float32")
        row.update(variant=args.variant, xla_flags=os.environ.get("XLA_FLAGS", ""),
                   device=getattr(dev, "device_kind", str(dev)), jax=jax.__version__)
        if i == 0:
            try:   # the kernels of one physics step, from the compiled excitation program
                cfg = rollout.SimConfig(chunk_size=batch, settle_time=0.05, unroll=args.unroll)
                sim = rollout.Simulator(cfg)
                th = gpu_bench._thetas(batch)
                settled, _ = sim.settle(th)
                sig = signal.random_vibration(duration=0.1, axis="x", fade_in=0.02)
                text = sim.excitation_program_text(th, settled, [sig], np.zeros(batch, int))
                k = scan_body_kernels(text)
                row.update(launches_per_step=k.get("launches"),
                           by_opcode=json.dumps(k.get("by_opcode", {})))
            except Exception as err:  # noqa: BLE001 - the count is best effort
                row.update(launches_per_step=None, by_opcode=f"failed: {err}")
        with open(out / "latency.jsonl", "a") as f:
            f.write(json.dumps(row, default=str) + "\n")
        print(json.dumps({k: row[k] for k in ("variant", "batch", "ms_per_step", "compile_s",
                                                "steps_per_s")}), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--batches", default="128,4096")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--unroll", type=int, default=1)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--print-best", type=int, metavar="BATCH",
                    help="print the XLA_FLAGS of the fastest variant at BATCH in --out, exit")
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--variant", default="default")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.print_best:
        rows = [json.loads(line) for line in open(out / "latency.jsonl")]
        rows = [r for r in rows if r["batch"] == args.print_best and r.get("ms_per_step")]
        print(min(rows, key=lambda r: r["ms_per_step"])["xla_flags"] if rows else "")
        return None
    if args.worker:
        return _worker(args)
    for name in args.variants.split(","):
        env = dict(os.environ)
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + VARIANTS[name]).strip()
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, "--worker", "--variant", name,
                               "--out", str(out), "--batches", args.batches,
                               "--duration", str(args.duration), "--unroll", str(args.unroll)],
                              env=env)
        print(f"variant {name}: exit {proc.returncode} in {time.perf_counter() - t0:.0f} s",
              flush=True)
    rows = [json.loads(line) for line in open(out / "latency.jsonl")]
    lines = ["| variant | batch | ms per batched step | steps/s | compile (s) | launches per step |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['batch']} | {r['ms_per_step']:.4f} | "
                     f"{r['steps_per_s']:.3g} | {r['compile_s']:.1f} | "
                     f"{r.get('launches_per_step', '')} |")
    dev = rows[0]["device"] if rows else "?"
    (out / "latency.md").write_text(f"device: {dev}\n\n" + "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

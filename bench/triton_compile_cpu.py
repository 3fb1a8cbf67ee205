"""Triton compile time of the fused kernels, measured on a machine without a GPU.

Plain Python: `python bench/triton_compile_cpu.py --out DIR [--kernels settle,excite]
[--fast-math] [--batch 128] [--settle-time 0.5] [--excite-steps 200]`.
Needs the standalone `triton` package (`pip install triton`; not a dependency of mjx_shm).
Why: Triton's compilation, not the GPU, decided whether the fused backend works
(bench/FINDINGS.md, "Why the fused kernels read and write packed rows"), and it can be measured
without a GPU: the kernel is lowered for CUDA on the CPU (the Triton module JAX would hand to
its GPU compiler), then compiled by the standalone Triton for an H100 (sm_90a) stage by stage:
ttir -> ttgir (where the coalescing pass is) -> LLVM IR -> PTX -> cubin (ptxas). Records
seconds per stage, tensor loads/stores in the module, registers and spill bytes (ptxas -v).
JAX's own Triton (bundled in jaxlib) is another build of the same compiler; the GPU
measurement (bench/kernel_compile.py) is the authority.
Writes DIR/triton_cpu.jsonl.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path


def lower_kernels(kernels, batch, settle_time, excite_steps, fast_math):
    """{name: Triton module text} of the fused kernels, lowered for CUDA on this machine."""
    import jax.numpy as jnp
    import numpy as np

    from mjx_shm.model import params
    from mjx_shm.simulate.engines import fused, rollout

    sim = fused.FusedSimulator(rollout.SimConfig(chunk_size=batch, settle_time=settle_time),
                               kernel="pallas", fast_math=fast_math)
    th = jnp.asarray(np.stack([params.get_set("thesis_initial").to_array()] * batch),
                     jnp.float32)
    return sim._runner.triton_texts(th, excite_steps, kernels)


def compile_module(path: Path, num_warps: int):
    """Stage seconds, and the PTX, of one Triton module compiled for sm_90a."""
    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")
    os.environ["TRITON_ALWAYS_COMPILE"] = "1"
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.backends.nvidia.compiler import CUDABackend

    stages_s, ptx = {}, {}
    original = CUDABackend.add_stages

    def add_stages(self, stages, options, language):
        original(self, stages, options, language)
        for name, fn in list(stages.items()):
            def timed(src, metadata, fn=fn, name=name):
                t0 = time.perf_counter()
                out = fn(src, metadata)
                stages_s[name] = round(time.perf_counter() - t0, 2)
                if name == "ptx":
                    ptx["text"] = out
                return out
            stages[name] = timed

    CUDABackend.add_stages = add_stages
    try:
        t0 = time.perf_counter()
        triton.compile(str(path), target=GPUTarget("cuda", 90, 32),
                       options={"num_warps": num_warps, "num_stages": 1})
        total = time.perf_counter() - t0
    finally:
        CUDABackend.add_stages = original
    return stages_s, round(total, 2), ptx.get("text")


def ptxas_usage(ptx_text: str, work: Path):
    """Registers and spill bytes per thread reported by Triton's own ptxas."""
    import triton

    bin_dir = Path(triton.__file__).parent / "backends" / "nvidia" / "bin"
    src = work / "kernel.ptx"
    src.write_text(ptx_text)
    for name in ("ptxas-blackwell", "ptxas"):        # the newer one reads the newest PTX
        exe = bin_dir / name
        if not exe.exists():
            continue
        run = subprocess.run([str(exe), "-arch=sm_90a", "-v", str(src), "-o",
                              str(work / "kernel.cubin")], capture_output=True, text=True)
        if run.returncode == 0:
            text = run.stdout + run.stderr
            regs = re.search(r"Used (\d+) registers", text)
            spill = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", text)
            return dict(registers=int(regs.group(1)) if regs else None,
                        spill_store_bytes=int(spill.group(1)) if spill else None,
                        spill_load_bytes=int(spill.group(2)) if spill else None)
    return {}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--kernels", default="settle,excite")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--settle-time", type=float, default=0.5)
    ap.add_argument("--excite-steps", type=int, default=200)
    ap.add_argument("--num-warps", type=int, default=1)
    ap.add_argument("--fast-math", action="store_true")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.worker:                 # a fresh process, so JAX's import does not share Triton's
        path = Path(args.worker)
        stages, total, ptx = compile_module(path, args.num_warps)
        usage = ptxas_usage(ptx, args.out) if ptx else {}
        print(json.dumps(dict(stages_s=stages, total_s=total, **usage)))
        return
    import jax

    jax.config.update("jax_platforms", "cpu")
    kernels = args.kernels.split(",")
    unknown = set(kernels) - {"settle", "excite"}
    if unknown:
        raise SystemExit(f"unknown kernel(s) {sorted(unknown)}: use settle, excite")
    t0 = time.perf_counter()
    modules = lower_kernels(kernels, args.batch, args.settle_time, args.excite_steps,
                            args.fast_math)
    lower_s = time.perf_counter() - t0
    import triton

    for name, text in modules.items():
        path = args.out / f"{name}{'_fast' if args.fast_math else ''}.ttir"
        path.write_text(text)
        run = subprocess.run([sys.executable, __file__, "--out", str(args.out), "--worker",
                              str(path), "--num-warps", str(args.num_warps)],
                             capture_output=True, text=True)
        if run.returncode != 0:
            raise SystemExit(f"compiling {path} failed:\n{run.stderr[-3000:]}")
        row = dict(kernel=name, fast_math=args.fast_math, batch=args.batch,
                   num_warps=args.num_warps,
                   tensor_loads=len(re.findall(r"tt\.load .*tensor<", text)),
                   tensor_stores=len(re.findall(r"tt\.store .*tensor<", text)),
                   module_chars=len(text), lower_both_s=round(lower_s, 2),
                   **json.loads(run.stdout.strip().splitlines()[-1]),
                   triton=triton.__version__, target="sm_90a (compiled on CPU)",
                   date=time.strftime("%Y-%m-%d"))
        with open(args.out / "triton_cpu.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()

#!/usr/bin/env bash
# The GPU measurements still owed to issue #6, in priority order, for one 10-minute call on
# one H100/H200 (bench/RESULTS.md, docs/STATUS.md). Usage: bench/gpu_todo.sh OUTDIR
# Expects mjx_shm importable (PYTHONPATH) and writes each script's results under OUTDIR.
# Each step has its own time limit so a slow one cannot starve the next; at most 8 files are
# kept (the device tool returns no more): tc.log, tc/triton_cpu.jsonl, fb/fused.{jsonl,md},
# tp/thesis_pass_fused.json or fx/fused.{jsonl,md}, lat/latency.{jsonl,md}.
set -u
out=${1:?usage: bench/gpu_todo.sh OUTDIR}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version --format=csv
python3 -c "import jax, triton; print('jax', jax.__version__, 'triton', triton.__version__, jax.devices())"
# Standalone Triton's stage-by-stage compile of the same kernels, on this host's CPU, in the
# background: a reading of the compiler if jaxlib's own compilation stalls.
(JAX_PLATFORMS=cpu timeout 200 python3 bench/triton_compile_cpu.py --out "$out/tc" \
    > "$out/tc.log" 2>&1 &)
# 1. The fused kernels: compile and step time, agreement with MJX on the GPU.
timeout 230 python3 bench/fused_bench.py --out "$out/fb" --batches 128,16384 2>&1 \
    | grep -v Warning
# 2. A thesis pass on the fused backend, only if step 1 produced a kernel row; otherwise the
#    same fused step inside XLA's scans (no Triton), whose compile and step time are unknown.
if grep -q '"kernel": "pallas", "batch": 128' "$out/fb/fused.jsonl" 2>/dev/null; then
    timeout 250 python3 bench/thesis_pass.py --out "$out/tp" --backend fused \
        --schedules concurrent --tag _fused 2>&1 | grep -v Warning | tail -30
else
    timeout 200 python3 bench/fused_bench.py --out "$out/fx" --kernel xla --batches 128 \
        --mjx-baseline 0 2>&1 | grep -v Warning | tail -5
fi
# 3. MJX's per-step latency under XLA command buffers.
timeout 100 python3 bench/latency.py --out "$out/lat" --batches 128,1024 2>&1 | tail -15
tail -5 "$out/tc.log"
# Keep under the 8 files the device tool returns: the Triton IR can be regenerated on a CPU.
rm -f "$out"/tc/*.ttir
ls -R "$out"

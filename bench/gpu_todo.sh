#!/usr/bin/env bash
# The GPU measurements still owed to issue #6 after session 8, in priority order, for one
# 10-minute call on one H100/H200 (bench/RESULTS.md, docs/STATUS.md). Usage:
# bench/gpu_todo.sh OUTDIR. Expects mjx_shm importable (PYTHONPATH); writes each script's
# results under OUTDIR, at most 8 files (the device tool returns no more): cold/fused.jsonl,
# fb/fused.{jsonl,md}, fm/fused.jsonl, tf/thesis_pass_fine_fix.json, lat/latency.{jsonl,md}.
# Each step has its own time limit so a slow one cannot starve the next.
set -u
out=${1:?usage: bench/gpu_todo.sh OUTDIR}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
F="-e Warning -e WARNING -e warp"
nvidia-smi --query-gpu=name,driver_version --format=csv
# 0. Cold start: the two kernels compiled side by side (--precompile) against one after the
#    other, each in a fresh process with an empty compilation cache (bench/NOTES.md entry 9).
for pc in "" "--precompile"; do
    MJX_SHM_JAX_CACHE=off timeout 80 python3 bench/fused_bench.py --out "$out/cold" \
        --batches 256 --mjx-baseline 0 $pc 2>&1 | grep -v $F | cut -c1-300
done
# 1. Fused steps/s and peak device memory at the batches the table lacks (1,024; 65,536).
timeout 120 python3 bench/fused_bench.py --out "$out/fb" --batches 1024,65536 \
    --mjx-baseline 0 2>&1 | grep -v $F
# 2. `fast_math` (short sin/cos/pow, ~25 % fewer spills): its effect on the step time.
timeout 60 python3 bench/fused_bench.py --out "$out/fm" --batches 256 --mjx-baseline 0 \
    --fast-math 2>&1 | grep -v $F
# 3. The 10x pass after the settled-pose fix (144 s before it).
timeout 240 python3 bench/thesis_pass.py --out "$out/tf" --sweep sweeps/thesis_fine.yaml \
    --schedules concurrent --tag _fine_fix 2>&1 | grep -v $F | tail -3
# 4. MJX's per-step latency under XLA command buffers (only the default variant ran so far).
timeout 150 python3 bench/latency.py --out "$out/lat" --batches 128 2>&1 | tail -15
rm -f "$out"/cold/fused.md "$out"/fm/fused.md
ls -R "$out"

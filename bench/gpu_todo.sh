#!/usr/bin/env bash
# The GPU measurements still owed to issue #6 (bench/RESULTS.md, docs/STATUS.md), for one
# H100/H200 in two calls of <= 10 minutes. Usage: bench/gpu_todo.sh OUTDIR [0|1|2|3|4] (no
# part: 0-2; 0: only step 0, the cold start, ~5 min; 3: fast_math A/B of the cold CLI pass,
# ~2 min; 4: fast_math A/B of the kernels' responses, ~2 min). Expects mjx_shm importable (PYTHONPATH); writes at most 8 files under OUTDIR (the
# device tool returns no more). Each step has its own time limit so a slow one cannot starve
# the next.
set -u
out=${1:?usage: bench/gpu_todo.sh OUTDIR [0|1|2|3|4]}
part=${2:-all}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
F="-e Warning -e WARNING -e warp"
nvidia-smi --query-gpu=name,driver_version --format=csv
if [ "$part" != 2 ] && [ "$part" != 3 ] && [ "$part" != 4 ]; then
# 0a. The latency target as a user meets it: one pass of sweeps/thesis.yaml through the CLI
#     from empty caches (no compilation cache, no cached synthetic reference), whole process.
t0=$(date +%s.%N)
MJX_SHM_JAX_CACHE=off timeout 170 python3 -m mjx_shm sweep sweeps/thesis.yaml --max-passes 1 \
    --schedule concurrent --no-progress --no-report --out /tmp/cli_cold 2>&1 | grep -v $F | tail -6
t1=$(date +%s.%N)
echo "{\"what\": \"cli_cold_thesis_pass\", \"wall_s\": $(python3 -c "import sys; print(round(float(sys.argv[2]) - float(sys.argv[1]), 1))" $t0 $t1)}" | tee "$out/cli_cold.json"
# 0b. Cold start: the two kernels compiled side by side (--precompile) against one after the
#     other, each in a fresh process with an empty compilation cache (bench/NOTES.md entry 9).
for pc in "" "--precompile"; do
    MJX_SHM_JAX_CACHE=off timeout 80 python3 bench/fused_bench.py --out "$out/cold" \
        --batches 256 --mjx-baseline 0 $pc 2>&1 | grep -v $F | cut -c1-300
done
if [ "$part" != 0 ]; then
# 1. Fused steps/s and peak device memory at the batches the table lacks (1,024; 65,536).
timeout 120 python3 bench/fused_bench.py --out "$out/fb" --batches 1024,65536 \
    --mjx-baseline 0 2>&1 | grep -v $F
# 2. `fast_math` (short sin/cos/pow, ~25 % fewer spills): its effect on the step time.
timeout 60 python3 bench/fused_bench.py --out "$out/fm" --batches 256 --mjx-baseline 0 \
    --fast-math 2>&1 | grep -v $F
fi
fi
if [ "$part" = 2 ] || [ "$part" = all ]; then
# 3. The 10x pass after the settled-pose fix (144 s before it).
timeout 240 python3 bench/thesis_pass.py --out "$out/tf" --sweep sweeps/thesis_fine.yaml \
    --schedules concurrent --tag _fine_fix 2>&1 | grep -v $F | tail -3
# 4. MJX's per-step latency under XLA command buffers (only the default variant ran so far).
timeout 150 python3 bench/latency.py --out "$out/lat" --batches 128 2>&1 | tail -15
fi
if [ "$part" = 3 ]; then
# 5. fast_math on and off: the cold CLI pass (wall time, timestamped log) and its results node
#    by node (bench/compare_runs.py); then the responses of the two kernels side by side.
for fm in 0 1; do
    t0=$(date +%s.%N)
    MJX_SHM_FAST_MATH=$fm MJX_SHM_JAX_CACHE=off timeout 150 python3 -m mjx_shm sweep \
        sweeps/thesis.yaml --max-passes 1 --schedule concurrent --no-progress --no-report \
        --out /tmp/cli_fm$fm 2>&1 | grep -v $F > "$out/cli_fm$fm.log"
    t1=$(date +%s.%N)
    echo "{\"what\": \"cli_cold_thesis_pass\", \"fast_math\": $fm, \"wall_s\": $(python3 -c "import sys; print(round(float(sys.argv[2]) - float(sys.argv[1]), 1))" $t0 $t1)}" | tee -a "$out/cli_fm.jsonl"
    tail -2 "$out/cli_fm$fm.log"
done
python3 bench/compare_runs.py /tmp/cli_fm1 /tmp/cli_fm0 | tee "$out/compare_fm.json"
fi
if [ "$part" = 4 ]; then
timeout 150 python3 bench/fused_bench.py --out "$out/fmc" --batches 256 --duration 10 \
    --mjx-baseline 0 --fast-math --compare-fast-math 2>&1 | grep -v $F | cut -c1-400
rm -f "$out"/fmc/fused.md "$out"/fmc/fused.parquet
fi
rm -f "$out"/cold/fused.md "$out"/fm/fused.md "$out"/cold/fused.parquet "$out"/fm/fused.parquet
ls -R "$out"

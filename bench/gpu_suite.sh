#!/usr/bin/env bash
# The GPU benchmarks of bench/RESULTS.md's H100 table, on one GPU, in parts that each fit a
# 10-minute call. Each step has its own time limit, so a slow one cannot starve the next.
#
# Usage: bench/gpu_suite.sh OUTDIR [PART ...]   (default: cold kernels)
#   cold      one thesis pass through the CLI from empty caches (whole process), then the two
#             fused kernels from empty caches one after the other and side by side (~4 min)
#   kernels   fused steps/s and peak memory against batch, with the MJX baseline and the
#             agreement check at the first batch; fast_math on at batch 256 (~7 min)
#   passes    the 10x-resolution pass (sweeps/thesis_fine.yaml) compiled; MJX per-step latency
#             under XLA's command-buffer variants (~7 min)
#   fastmath  the cold CLI pass with fast_math off and on, compared node by node; the two
#             kernels' responses side by side over 10 s (~5 min)
#   recovery  the identifiability recovery study of 32 hidden sets, all 32 parameters free,
#             for sweeps/thesis.yaml (docs/identify.md), its wall time and coverage (~5 min);
#             central differences of 0.02 in u (RECOVERY_STEP): the GPU simulates in float32,
#             where the default 1e-3 would difference round-off
#   recover   `mjx-shm recover` on sweeps/thesis.yaml (all 32 parameters, 40 s records): one
#             hidden set (RECOVER_HIDDEN), noise-free with the fit's own excitation, the
#             strategies of RECOVER_STRATEGIES (default least_squares), to RECOVER_TIMEOUT s
#             (default 500; ~5 min a least-squares fit, ~4 min a pair-wise one on an H100);
#             RECOVER_HIDDEN > 1 sets run side by side (--side-by-side RECOVER_HIDDEN: their
#             simulations in shared batches), RECOVER_FLAGS replaces the default
#             "--no-labels --no-identify"
#   recover8  the same with 8 hidden sets side by side, least squares: the study of the
#             issue's target (one fit's time if the batches of 8 fits cost one fit's).
#             Both leave the whole study in OUTDIR/PART.tar.gz; RECOVER_FROM=that file resumes
#             it in a later call; RECOVER_SWEEP, RECOVER_CONDITIONS replace sweeps/thesis.yaml
#             and "same"
#   cache     the fused kernels' first batch from an empty persistent compilation cache and
#             in a second process reading it (~2 min)
#   native    the native CPU backend on all the host's cores (JAX on the CPU) (~1.5 min)
#   warm      one sequential thesis pass, compiled first (bench/thesis_pass.py), with the
#             long record and with ensemble 4 (~4 min)
#   converge  the whole sweeps/thesis.yaml to convergence through the CLI, sequential order,
#             cold; with ENSEMBLE=K set, simulation.ensemble K (~5 min)
# Expects mjx_shm importable (PYTHONPATH or an installed package) and python3 with the GPU's
# JAX. Writes JSON/JSONL records and logs under OUTDIR (bench/README.md lists them).
set -u
out=${1:?usage: bench/gpu_suite.sh OUTDIR [cold|kernels|passes|fastmath ...]}
shift
parts=${*:-cold kernels}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
F="-e Warning -e WARNING -e warp"
nvidia-smi --query-gpu=name,driver_version --format=csv

cli_pass() {  # cli_pass NAME [ENV=VALUE ...]: a cold CLI thesis pass, its wall time as JSON
    local name=$1; shift
    local t0 t1
    t0=$(date +%s.%N)
    env "$@" MJX_SHM_JAX_CACHE=off timeout 170 python3 -m mjx_shm sweep sweeps/thesis.yaml \
        --max-passes 1 --schedule concurrent --no-progress --no-report --out "/tmp/$name" \
        2>&1 | grep -v $F > "$out/$name.log"
    t1=$(date +%s.%N)
    python3 -c "import json, sys; print(json.dumps({'what': 'cli_cold_thesis_pass',
        'name': sys.argv[1], 'env': sys.argv[2:-2], 'wall_s': round(float(sys.argv[-1]) -
        float(sys.argv[-2]), 1)}))" "$name" "$@" "$t0" "$t1" | tee -a "$out/cli_pass.jsonl"
    tail -2 "$out/$name.log"
}

for part in $parts; do
case $part in
cold)
    cli_pass cli_cold
    for pc in "" "--precompile"; do
        MJX_SHM_JAX_CACHE=off timeout 80 python3 bench/fused_bench.py --out "$out/cold" \
            --batches 256 --mjx-baseline 0 $pc 2>&1 | grep -v $F | cut -c1-300
    done
    ;;
kernels)
    timeout 360 python3 bench/fused_bench.py --out "$out/kernels" \
        --batches 256,1024,4096,16384,65536 2>&1 | grep -v $F
    timeout 60 python3 bench/fused_bench.py --out "$out/kernels_fast_math" --batches 256 \
        --mjx-baseline 0 --fast-math 2>&1 | grep -v $F
    ;;
passes)
    timeout 240 python3 bench/thesis_pass.py --out "$out/passes" \
        --sweep sweeps/thesis_fine.yaml --schedules concurrent --tag _fine 2>&1 | grep -v $F | tail -3
    timeout 150 python3 bench/latency.py --out "$out/latency" --batches 128 2>&1 | tail -15
    ;;
fastmath)
    cli_pass cli_fm0 MJX_SHM_FAST_MATH=0
    cli_pass cli_fm1 MJX_SHM_FAST_MATH=1
    python3 bench/compare_runs.py /tmp/cli_fm1 /tmp/cli_fm0 | tee "$out/compare_fm.json"
    timeout 150 python3 bench/fused_bench.py --out "$out/fast_math_ab" --batches 256 \
        --duration 10 --mjx-baseline 0 --fast-math --compare-fast-math 2>&1 | grep -v $F | cut -c1-400
    ;;
recovery)
    t0=$(date +%s.%N)
    timeout ${RECOVERY_TIMEOUT:-330} python3 -m mjx_shm identify --sweep sweeps/thesis.yaml --free all \
        --recovery 32 --chunk-size 8192 --step ${RECOVERY_STEP:-0.02} --out "$out/recovery" \
        2>&1 | grep -v $F | tail -25
    t1=$(date +%s.%N)
    python3 -c "import sys; print('{\"what\": \"recovery_32_all\", \"wall_s\": %.1f}' % (
        float(sys.argv[2]) - float(sys.argv[1])))" "$t0" "$t1" | tee -a "$out/recovery.jsonl"
    ;;
recover|recover8)
    # the study runs in /tmp/$part (its folders are deeper than a device call brings back);
    # OUTDIR gets its log, tables and the whole study as $part.tar.gz, which RECOVER_FROM=FILE
    # unpacks before a later run: the study then resumes where it stopped (fits, labels).
    # The fits' gains.parquet (the pass-end gains for plots, ~10 MB a fit of 40 s records;
    # a resumed fit writes its own again) stay out of it, or 8 fits overrun what a device
    # call brings back (16 MiB a file). RECOVER_TIMEOUT leaves the call's last minute for
    # the stopped study's cleanup and the tarball.
    hidden=${RECOVER_HIDDEN:-1}
    [ "$part" = recover8 ] && hidden=8
    study=/tmp/$part
    mkdir -p "$study"
    [ -n "${RECOVER_FROM:-}" ] && tar -xzf "$RECOVER_FROM" -C "$study"
    timeout ${RECOVER_TIMEOUT:-500} python3 -m mjx_shm recover --sweep ${RECOVER_SWEEP:-sweeps/thesis.yaml} \
        --hidden $hidden --side-by-side $hidden --conditions ${RECOVER_CONDITIONS:-same} \
        ${RECOVER_FLAGS:---no-labels --no-identify} \
        --strategies ${RECOVER_STRATEGIES:-least_squares} --out "$study" \
        2>&1 | grep -v $F > "$out/$part.log"          # in OUTDIR as it runs: kept if cut off
    grep -E "recover:|least squares:|native|pass [0-9]+:|\|" "$out/$part.log" | tail -80
    cp "$study"/recovery_*.parquet "$study"/recovery.md "$out" 2>/dev/null
    tar -czf "$out/$part.tar.gz" --exclude=gains.parquet -C "$study" .
    ;;
cache)
    # JAX's persistent compilation cache across processes: the fused kernels' first batch
    # from an empty cache, then in a second process reading it
    export MJX_SHM_JAX_CACHE=/tmp/mjx_shm_cache_$$
    for run in empty warm; do
        t0=$(date +%s.%N)
        timeout 150 python3 bench/fused_bench.py --out "$out/cache_$run" --batches 256 \
            --mjx-baseline 0 2>&1 | grep -v $F | cut -c1-300 | tail -2
        t1=$(date +%s.%N)
        python3 -c "import sys; print('{\"what\": \"process_with_cache\", \"cache\": \"%s\", \"wall_s\": %.1f}' % (
            sys.argv[3], float(sys.argv[2]) - float(sys.argv[1])))" "$t0" "$t1" "$run" \
            | tee -a "$out/cache.jsonl"
    done
    cat "$out"/cache_*/fused.jsonl > "$out/cache_fused.jsonl" 2>/dev/null
    unset MJX_SHM_JAX_CACHE
    ;;
native)
    JAX_PLATFORMS=cpu timeout 100 python3 bench/native_bench.py --out "$out/native" \
        --batches 1,16,64 --threads 1,$(nproc) 2>&1 | grep -v $F | tail -20
    ;;
warm)
    for k in 1 4; do
        timeout 200 python3 bench/thesis_pass.py --out "$out/warm" --schedules sequential \
            --ensemble $k --tag _k$k 2>&1 | grep -v $F | tail -2 | cut -c1-600
    done
    ;;
converge)
    sweep=sweeps/thesis.yaml
    if [ -n "${ENSEMBLE:-}" ]; then
        sweep=/tmp/thesis_ensemble.yaml
        sed "s/^  backend: auto/  backend: auto\n  ensemble: $ENSEMBLE/" sweeps/thesis.yaml > $sweep
    fi
    t0=$(date +%s.%N)
    MJX_SHM_JAX_CACHE=off timeout ${CONVERGE_TIMEOUT:-420} python3 -m mjx_shm sweep $sweep --schedule sequential \
        --no-progress --no-report --out "$out/converge${ENSEMBLE:-}" 2>&1 | grep -v $F | tail -12
    t1=$(date +%s.%N)
    python3 -c "import sys; print('{\"what\": \"converge\", \"ensemble\": \"%s\", \"wall_s\": %.1f}' % (
        sys.argv[3], float(sys.argv[2]) - float(sys.argv[1])))" "$t0" "$t1" "${ENSEMBLE:-1}" \
        | tee -a "$out/converge.jsonl"
    ;;
*)
    echo "unknown part: $part (cold, kernels, passes, fastmath, recovery, recover, recover8, cache, native, warm, converge)" >&2
    exit 2
    ;;
esac
done
ls -R "$out"

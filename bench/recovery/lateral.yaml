# Recovery study of the lateral motion alone (docs/search.md, "Lateral starts"): the 16
# lateral parameters of sweeps/thesis.yaml (roll and yaw of every joint), 12 s records at
# 50 Hz on the native backend; the other 16 stay at the start set's values, where the hidden
# sets have them too. Lateral is where the least-squares fit of all 32 parameters met local
# minima (bench/RECOVERY.md). Run by
#   .venv/bin/mjx-shm recover --sweep bench/recovery/lateral.yaml --hidden 8 \
#       --conditions same --no-labels --no-identify --out bench/out/lateral
# which replaces the reference with SYNTHETIC ones made at hidden grid nodes.
name: lateral

# SYNTHETIC reference: gains simulated from the thesis's outcome set (Table 4-1) plus 5 %
# noise. The measured gains (Mirakhorlo et al. 2022) are not bundled; to use them, put
# them in a reference table (columns motion, segment, dof, freq_hz, gain; see
# docs/DESIGN.md) and replace this block with
#   reference: {file: path/to/mirakhorlo2022_gains.parquet}
# (relative paths are looked up next to this file, then in the current directory).
reference:
  synthetic: {params: thesis_grid, seed: 0, noise: 0.05}

start: thesis_initial          # Table 4-1 "Initial values"

simulation:
  timestep: 0.001              # Sec 3.2: the longest step the model tolerates
  duration: 12.0               # s (the thesis: 40)
  sample_rate: 50.0            # Hz (the thesis: 100)
  settle_time: 3.0             # s of settling on the seat before the excitation
  signal_seed: 0
  backend: native

# The thesis's criterion (Eqs 3.2-3.7). `new` (Eqs 6.1-6.4) is the Sec 6.1 improvement:
# smoother surfaces and high values for infeasible fits.
criterion: original

pairs:
  # lateral seat motion
  - {motion: lateral, params: [Swx, Dwx], grid: table}
  - {motion: lateral, params: [Swz, Dwz], grid: table}
  - {motion: lateral, params: [Strx, Dtrx], grid: table}
  - {motion: lateral, params: [Strz, Dtrz], grid: table}
  - {motion: lateral, params: [Shx, Dhx], grid: table}
  - {motion: lateral, params: [Shz, Dhz], grid: table}
  - {motion: lateral, params: [Snx, Dnx], grid: table}
  - {motion: lateral, params: [Snz, Dnz], grid: table}

# The least-squares strategy with its defaults (a new sweep's; the thesis's pair-wise
# procedure is `strategy: pairwise`, as in sweeps/thesis.yaml).
loop: {max_passes: 5}

# One chunk holds the largest grid (Snz/Dnz: 140 nodes + incumbent) and the largest round of
# the concurrent schedule (253 rows); on a GPU a step costs about the same from batch 64 to
# 1,024 (bench/RESULTS.md), so padding to 256 is free there.
batch: {chunk_size: 256}
output: bench/out/lateral

# Recovery study (docs/search.md, "Why steps along the linearised model"): a shortened twin
# of sweeps/thesis.yaml, all 32 parameters, 12 s records at 50 Hz on the native backend, so
# that a least-squares fit of it takes minutes on 2 CPU cores instead of a GPU. Run by
#   .venv/bin/mjx-shm recover --sweep bench/recovery/thesis_12s.yaml --hidden 2 \
#       --conditions same --no-labels --no-identify --out bench/out/thesis_12s
# which replaces the reference with SYNTHETIC ones made at hidden grid nodes; add
# `loop: {least_squares: {surrogate_steps: 0}}` for the iterations on the records alone.
#
# The thesis's grid search (Wu 2022, Sec 3.4) as one sweep, with the loop of Sec 6.1.
#
# Pairs in Table 3-3 order: vertical first (fewest gains and parameters), then fore-aft,
# then lateral; every grid is the bundled Table 3-5 grid (`grid: table`;
# mjx_shm.model.params.GRID_TABLE, which also says where the 7 grids that Table 3-5
# omits or misprints came from). Expensive: 1309 nodes per pass (plus one incumbent per pair), each a 40 s simulation.
name: thesis_12s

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
  # vertical seat motion
  - {motion: vertical, params: [Swt, Dwt], grid: table}
  - {motion: vertical, params: [Sp, Ds], grid: table}
  - {motion: vertical, params: [Sth, Dss], grid: table}
  # fore-aft seat motion
  - {motion: fore_aft, params: [Shy, Dhy], grid: table}
  - {motion: fore_aft, params: [Swy, Dwy], grid: table}
  - {motion: fore_aft, params: [Stry, Dtry], grid: table}
  - {motion: fore_aft, params: [Sto, Dsb], grid: table}
  - {motion: fore_aft, params: [Sny, Dny], grid: table}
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
output: bench/out/thesis_12s

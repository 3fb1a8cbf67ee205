# Recovery study (bench/RECOVERY.md, "All 32 parameters of sweeps/thesis.yaml on one GPU"):
# sweeps/thesis.yaml with the least-squares strategy from 4 starts per fit and ftol 1e-4
# (the default: 1 start, ftol 1e-3). Run by `mjx-shm recover --sweep
# bench/recovery/thesis_starts4.yaml --hidden 8 --conditions same ...`, which replaces the
# reference with SYNTHETIC ones made at hidden grid nodes.
#
# The thesis's grid search (Wu 2022, Sec 3.4) as one sweep, with the loop of Sec 6.1.
#
# Pairs in Table 3-3 order: vertical first (fewest gains and parameters), then fore-aft,
# then lateral; every grid is the bundled Table 3-5 grid (`grid: table`;
# mjx_shm.model.params.GRID_TABLE, which also says where the 7 grids that Table 3-5
# omits or misprints came from). Expensive: 1309 nodes per pass (plus one incumbent per pair), each a 40 s simulation.
name: recovery_thesis_starts4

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
  duration: 40.0               # s of excitation analysed
  sample_rate: 100.0           # Hz
  settle_time: 3.0             # s of settling on the seat before the excitation
  signal_seed: 0
  backend: auto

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

# Sec 6.1: repeat all grids until the total criterion changes by less than 1 %. The thesis's
# own procedure, kept as it is for reproducing the thesis: on references with a known answer
# it stops at a pair-wise minimum (bench/RECOVERY.md); `--strategy least_squares` (a new
# sweep's default) fits every parameter at once.
loop: {strategy: least_squares, max_passes: 5, least_squares: {starts: 4, ftol: 1.0e-4}}

# One chunk holds the largest grid (Snz/Dnz: 140 nodes + incumbent) and the largest round of
# the concurrent schedule (253 rows); on a GPU a step costs about the same from batch 64 to
# 1,024 (bench/RESULTS.md), so padding to 256 is free there.
batch: {chunk_size: 256}
output: results/recovery_thesis_starts4

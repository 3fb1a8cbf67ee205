# sweeps/thesis.yaml at 10x the resolution per axis: every Table 3-5 step divided by 10
# (`grid: {table: 10}`), the finer search the thesis wished for in Sec 6.1. 101,236 nodes per
# pass (77x thesis.yaml's 1,309), each a 40 s simulation: a GPU job (bench/RESULTS.md has its
# time on one GPU), with the motions' chains run concurrently so that each round fills the GPU.
#
# The thesis's grid search (Wu 2022, Sec 3.4) as one sweep, with the loop of Sec 6.1.
#
# Pairs in Table 3-3 order: vertical first (fewest gains and parameters), then fore-aft,
# then lateral; every grid is the bundled Table 3-5 grid (`grid: table`;
# mjx_shm.model.params.GRID_TABLE, which also says where the 7 grids that Table 3-5
# omits or misprints came from). Expensive: 1309 nodes per pass (plus one incumbent per pair), each a 40 s simulation.
name: thesis_fine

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
  - {motion: vertical, params: [Swt, Dwt], grid: {table: 10}}
  - {motion: vertical, params: [Sp, Ds], grid: {table: 10}}
  - {motion: vertical, params: [Sth, Dss], grid: {table: 10}}
  # fore-aft seat motion
  - {motion: fore_aft, params: [Shy, Dhy], grid: {table: 10}}
  - {motion: fore_aft, params: [Swy, Dwy], grid: {table: 10}}
  - {motion: fore_aft, params: [Stry, Dtry], grid: {table: 10}}
  - {motion: fore_aft, params: [Sto, Dsb], grid: {table: 10}}
  - {motion: fore_aft, params: [Sny, Dny], grid: {table: 10}}
  # lateral seat motion
  - {motion: lateral, params: [Swx, Dwx], grid: {table: 10}}
  - {motion: lateral, params: [Swz, Dwz], grid: {table: 10}}
  - {motion: lateral, params: [Strx, Dtrx], grid: {table: 10}}
  - {motion: lateral, params: [Strz, Dtrz], grid: {table: 10}}
  - {motion: lateral, params: [Shx, Dhx], grid: {table: 10}}
  - {motion: lateral, params: [Shz, Dhz], grid: {table: 10}}
  - {motion: lateral, params: [Snx, Dnx], grid: {table: 10}}
  - {motion: lateral, params: [Snz, Dnz], grid: {table: 10}}

# Sec 6.1: repeat all grids until the total criterion changes by less than 1 %.
loop: {strategy: pairwise, max_passes: 5, abs_tol: null, rel_tol: 0.01, refine: false,
       schedule: concurrent}

# Large chunks: at this size the GPU is throughput-bound (12-13.5 M steps/s from batch
# 16,384 on an H100); a concurrent round holds 7,000-19,500 rows.
batch: {chunk_size: 16384}
output: results/thesis_fine

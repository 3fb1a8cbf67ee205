# Recovery study (bench/RECOVERY.md): the three vertical pairs of Table 3-3 on their Table 3-5
# grids, 40 s records (the thesis's length). Run by
# `mjx-shm recover --sweep bench/recovery/vertical_40s.yaml ...`, which replaces the
# reference below with SYNTHETIC ones made at hidden grid nodes.
name: recovery_vertical_40s
reference:
  synthetic: {params: thesis_grid, seed: 0, noise: 0.05}
start: thesis_initial
simulation: {timestep: 0.001, duration: 40.0, sample_rate: 50.0, settle_time: 1.5,
             signal_seed: 0, backend: auto}
criterion: new
pairs:
  - {motion: vertical, params: [Swt, Dwt], grid: table}
  - {motion: vertical, params: [Sp, Ds], grid: table}
  - {motion: vertical, params: [Sth, Dss], grid: table}
loop: {max_passes: 5, rel_tol: 0.01}
batch: {chunk_size: 64}
output: bench/out/recovery_vertical_40s

# Recovery study (bench/RECOVERY.md): the three vertical pairs of Table 3-3 on their Table 3-5
# grids, 12 s records. Run by `mjx-shm recover --sweep bench/recovery/vertical.yaml ...`,
# which replaces the reference below with SYNTHETIC ones made at hidden grid nodes.
# As vertical.yaml, with its identify intervals calibrated by the recovery study of
# vertical.yaml (hidden-set seed 0: interval_scale 3.70); run with another --seed, it tests
# that calibration on hidden sets it was not measured on.
name: recovery_vertical_calibrated
reference:
  synthetic: {params: thesis_grid, seed: 0, noise: 0.05}
start: thesis_initial
simulation: {timestep: 0.001, duration: 12.0, sample_rate: 50.0, settle_time: 1.5,
             signal_seed: 0, backend: auto}
criterion: new
pairs:
  - {motion: vertical, params: [Swt, Dwt], grid: table}
  - {motion: vertical, params: [Sp, Ds], grid: table}
  - {motion: vertical, params: [Sth, Dss], grid: table}
loop: {max_passes: 5, rel_tol: 0.01}
batch: {chunk_size: 64}
output: bench/out/recovery_vertical_calibrated
identify: {interval_scale: 3.70}

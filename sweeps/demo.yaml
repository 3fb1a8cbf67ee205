# A small, fast sweep (about a minute on 2 CPU cores): six parameters, one stiffness and one
# damping per seat motion, fitted all at once by the default strategy (least squares in log
# space inside the grids' ranges, docs/search.md), then the identifiability analysis at the
# answer (which values the data determine: report.md's opening, params.yaml's comments).
# Short simulations. The thesis's own pair-wise procedure: sweeps/thesis.yaml, or
# `--strategy pairwise` here.
name: demo

# SYNTHETIC reference: gains simulated from the thesis's outcome set (Table 4-1) plus 5 %
# noise, so the search has a known answer: thesis_grid. Not measured data.
reference:
  synthetic: {params: thesis_grid, seed: 0, noise: 0.05}

# The known answer's other 26 parameters, so the answer is within reach; the six tuned ones
# start at Table 4-1's initial values (thesis_initial; Sto's 100000 lies above its grid and
# the fit starts it at the grid's edge, 60000).
start:
  set: thesis_grid
  values: {Sp: 80000, Ds: 950, Sto: 100000, Dsb: 800, Swx: 10000, Dwx: 10}

simulation:
  timestep: 0.001
  duration: 12.0               # short: coarse spectra, but enough to rank 9 nodes
  sample_rate: 50.0
  settle_time: 1.5
  signal_seed: 0
  backend: auto

criterion: new                 # Eqs 6.1-6.4 (Sec 6.1)

pairs:
  - motion: vertical
    params: [Sp, Ds]
    grid:
      Sp: {lower: 80000, upper: 100000, resolution: 10000}
      Ds: {lower: 0, upper: 1500, resolution: 750}
  - motion: fore_aft
    params: [Sto, Dsb]
    grid:
      Sto: {lower: 20000, upper: 60000, resolution: 20000}
      Dsb: {lower: 0, upper: 1600, resolution: 800}
  - motion: lateral
    params: [Swx, Dwx]
    grid:
      Swx: {values: [500, 2000, 10000]}
      Dwx: {lower: 0, upper: 20, resolution: 10}

# The grids give each parameter's range (the fit's bounds); with `--strategy pairwise` they are
# searched node by node, two passes (both tolerances off, so the second shows the loop).
loop:
  strategy: least_squares
  least_squares: {iterations: 30, starts: 1, noise_draws: 4}
  max_passes: 2
  abs_tol: null
  rel_tol: null

batch: {chunk_size: 16}        # one Jacobian's 13 rows (or a 3x3 grid plus its incumbent)
output: results/demo

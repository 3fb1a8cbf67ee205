# Comfort sweep (mjx-shm comfort --sweep sweeps/comfort_seat.yaml; docs/comfort.md):
# head VDV (z, Wk) over seat-pan contact stiffness x damping, thesis_grid body, one SYNTHETIC
# ISO 8608 class C road ride at 80 km/h moving the seat frame along x, y, z at once. The nine
# rows run as one batch. Kept small for a 2-core CPU.
name: comfort_seat
params: thesis_grid
ride: {road: C, speed: 80, duration: 12, seed: 0}
skip: 2.0
metric: {location: head, axis: z, metric: vdv}
grid:
  Sp: [60000, 95000, 130000]      # seat-pan contact stiffness, N/m (thesis_grid: 95000)
  Ds: [300, 750, 1500]            # seat-pan contact damping, N s/m (thesis_grid: 750)
simulation: {backend: auto, timestep: 0.001, sample_rate: 100, settle_time: 2.0}

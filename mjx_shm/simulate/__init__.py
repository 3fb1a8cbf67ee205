"""Settle the seated model on the seat and shake the platform: the simulate stage.

Two layers, then the stage's own modules on top (each imports only what lies below it):

  physics/   the model's physics, whatever runs it: the rigid-body tree unrolled into
             scalars (tree.py), the seat contact law (contact.py), the platform motion
             (signal.py), the divergence rule on recorded responses (divergence.py) and the
             same scalar programs written out as C (codegen.py). Imports `mjx_shm.model` and
             other physics modules only.
  engines/   what runs that physics, one module per engine: MJX (rollout.py), the fused
             GPU kernel (fused.py, kernel.py), the native C backend (native.py,
             native_step.c), MuJoCo C (mujoco_c.py, mujoco_pool.py), several hosts
             (distributed.py), and the protocol every backend implements (protocol.py).
             Imports `mjx_shm.model`, `simulate.physics` and other engines.
  backend.py     the choice among the engines (`make_backend`, `resolve_backend`);
  simulation.py  `Simulation`: requests batched for the chosen backend, rows cached,
                 divergence judged the same way for every backend;
  coalesce.py    `Coalesced`: one `Simulation` shared by several threads, their calls merged
                 into one batch (fits side by side);
  settings.py    `SimSettings`, what a run is asked to do (no JAX);
  timeseries.py  the long-format parquet of simulated responses;
  commands.py    the `mjx-shm simulate` command.

docs/simulation.md describes the backends and what they measured.
"""

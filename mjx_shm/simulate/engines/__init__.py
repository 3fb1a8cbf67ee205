"""What runs the model's physics (`mjx_shm.simulate`, second layer): one module per engine.

protocol.py (`Backend`, `Batch`: what every backend does and returns), rollout.py (MJX; the
settings and records the engines share: `SimConfig`, `ModelSetup`, `Responses`), fused.py and
kernel.py (the fused step as one GPU kernel), native.py with native_step.c (the same step
compiled to C), mujoco_c.py and mujoco_pool.py (the MuJoCo C reference in worker processes),
distributed.py (several hosts), mjx_quiet.py (MJX imported quietly). These modules import
`mjx_shm.model`, `mjx_shm.simulate.physics` and each other: never the choice among them
(`simulate.backend`), `Simulation` or the settings above them.
"""

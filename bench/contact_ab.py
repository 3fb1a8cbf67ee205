"""MuJoCo C backend speed with the current contact code against an older version of
`simulate/physics/contact.py` (A/B in one process, runs interleaved). Plain Python:
`python bench/contact_ab.py OLD_CONTACT.py` (e.g.
`git show REV:mjx_shm/simulate/physics/contact.py`).
One 2.5 s simulation (0.5 s settling, 2 s vertical shaking) per run, 6 runs each, first dropped.
"""
import time, numpy as np, importlib.util, sys
from mjx_shm.simulate.engines import mujoco_c, rollout
from mjx_shm.simulate.physics import signal, contact
from mjx_shm.model import params
spec = importlib.util.spec_from_file_location("contact_old", sys.argv[1])
old = importlib.util.module_from_spec(spec); sys.modules["contact_old"] = old; spec.loader.exec_module(old)
new = (contact.contact_forces, contact.to_xfrc)
olds = (old.contact_forces, old.to_xfrc)
sim = mujoco_c.CSimulator(rollout.SimConfig(settle_time=0.5))
th = params.get_set("thesis_grid").to_array()
sig = signal.random_vibration(duration=2.0, axis="z")
res = {"old": [], "new": []}; segs = {}
for rep in range(6):
    for name, fns in (("old", olds), ("new", new)):
        contact.contact_forces, contact.to_xfrc = fns
        t = time.perf_counter(); r = sim.simulate(th, sig); res[name].append(time.perf_counter() - t)
        segs[name] = r.segments
for k, v in res.items():
    print(k, "median s per 2,500 steps", round(float(np.median(v[1:])), 4), "steps/s", round(2500 / np.median(v[1:])))
print("max |diff|", float(abs(segs["old"] - segs["new"]).max()))

"""The batch axis sharded over several devices gives the same responses and grid choice as the
unsharded reference, each row simulated on its own (4 CPU devices forced in a subprocess,
since XLA reads the flag at start-up; the reference is MuJoCo C, which equals the one-device
MJX rollout to round-off, so the test compiles the MJX programs once)."""

import json
import os
import subprocess
import sys
import textwrap

_SCRIPT = textwrap.dedent("""
    import dataclasses, json, jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from mjx_shm.model import names, params
    from mjx_shm.search.loop import choose
    from mjx_shm.simulate.engines import rollout
    from mjx_shm.simulate.physics import signal
    assert len(jax.local_devices()) == 4, jax.local_devices()
    grid = params.get_set("thesis_grid").to_array()
    thetas = np.repeat(grid[None], 6, axis=0)
    thetas[:, names.PARAM_INDEX["Sp"]] *= np.array([0.8, 0.9, 1.0, 1.1, 1.2, 1.3])
    sig = signal.random_vibration(duration=0.4, seed=2, axis="z", fade_in=0.1)
    from mjx_shm.simulate.engines import mujoco_c
    cfg = rollout.SimConfig(settle_time=0.2, chunk_size=6, devices=4)
    sim = rollout.Simulator(cfg)
    settled, t = sim.settle(thetas)
    r = sim.excite(thetas, settled, t, sig)
    # the unsharded reference: each row on its own, MuJoCo C in float64 (which equals the
    # one-device MJX rollout to round-off, tests/test_simulation.py)
    csim = mujoco_c.CSimulator(dataclasses.replace(cfg, devices=None))
    ref = np.concatenate([csim.simulate(th, sig).segments for th in thetas])
    out = {}
    for devices, segs in ((1, ref), (4, r.segments)):
        score = np.abs(segs[:, :, 2, 2]).max(axis=1)     # pelvis z excursion
        out[devices] = dict(segments=segs.tolist(), choice=int(choose(score[:-1], score[-1])))
    print("RESULT" + json.dumps(out))
""")


def test_sharded_batch_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu", MJX_SHM_JAX_CACHE="off")
    proc = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                          env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT"))
    out = json.loads(line[len("RESULT"):])
    import numpy as np
    one, four = np.array(out["1"]["segments"]), np.array(out["4"]["segments"])
    assert np.abs(one).max() > 1e-4
    # The same float64 trajectories, sharded over four devices: equal to round-off.
    np.testing.assert_allclose(four, one, atol=1e-12)
    assert out["1"]["choice"] == out["4"]["choice"]

"""The backend protocol (`simulate.backend`): every backend name the sweep accepts has an
adapter, and the MuJoCo C process pool returns, through the protocol, what the C simulator
returns for the same row and signal (the reference)."""

import numpy as np

from mjx_shm.model import names, params
from mjx_shm.simulate import backend
from mjx_shm.simulate.engines import mujoco_c
from mjx_shm.simulate.settings import SimSettings

# m, rad: the pool runs the same float64 C code in another process, so only round-off could
# differ (none is expected).
_TOLERANCE = 1e-12

SETTINGS = SimSettings(duration=1.5, settle_time=0.2, sample_rate=50.0, backend="mujoco")
THETA = params.get_set("thesis_grid").to_array()


def test_every_named_backend_has_an_adapter():
    for name in names.BACKENDS[1:]:
        assert backend.resolve_backend(name) == name
    assert backend.resolve_backend("auto") in names.BACKENDS[1:]


def test_mujoco_pool_returns_the_c_simulators_rows():
    config = SETTINGS.sim_config()
    signals = [SETTINGS.signal(m) for m in names.MOTIONS]
    thetas = np.stack([THETA, THETA * 1.1])
    which = np.array([2, 0])                             # vertical, then fore-aft
    pool = backend.make_backend("mujoco", config, workers=1)
    try:
        out = pool.simulate(thetas, signals, which)
    finally:
        pool.close()
    assert pool.name == "mujoco" and pool.segments_dtype == np.float64
    c = mujoco_c.CSimulator(config)
    for i in range(2):
        ref = c.simulate(thetas[i], signals[which[i]])
        np.testing.assert_allclose(out.segments[i], ref.segments[0], rtol=0, atol=_TOLERANCE)
        assert out.diverged[i] == ref.diverged[0]
        assert out.settle_time[i] == ref.settle_time[0]
    assert out.segments.shape == (2,) + ref.segments.shape[1:]
    assert len(out.warnings) == 2

"""MJX against MuJoCo C, with the batch axis sharded over several devices: one compile of the
MJX programs checks both that the MJX rollout is the MuJoCo C model and that sharding the batch
changes nothing (4 CPU devices forced in a subprocess, since XLA reads the flag at start-up).

Each row is compared with MuJoCo C simulating that row alone in float64, which is what one
device would compute: MJX and MuJoCo C run the same float64 arithmetic in a different order,
and over 0.5 s of shaking the responses agree to ~1e-10 m (measured 2026-12-12); 1e-7 m /
1e-6 rad leaves margin. Rows on different devices that hold the same parameters and the same
signal (once as a one-axis signal, once as a combined one with two zero columns) must be equal
bit for bit, and the grid choice made from the sharded rows must be the unsharded one.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

from mjx_shm.search.loop import choose

_MJX_TOL_M = 1e-7
_MJX_TOL_RAD = 1e-6

_SCRIPT = textwrap.dedent("""
    import dataclasses, json, jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from mjx_shm.model import names, params
    from mjx_shm.simulate.engines import mujoco_c, rollout
    from mjx_shm.simulate.physics import signal
    assert len(jax.local_devices()) == 4, jax.local_devices()

    def as_three_columns(sig):
        j = "xyz".index(sig.axis)
        cols = [np.zeros((sig.n_samples, 3)) for _ in range(3)]
        for arr, x in zip(cols, (sig.acceleration, sig.velocity, sig.displacement)):
            arr[:, j] = x
        return signal.PlatformSignal(time=sig.time, acceleration=cols[0], velocity=cols[1],
                                     displacement=cols[2], dt=sig.dt)

    def combined(duration, seeds, fade_in):
        parts = [signal.random_vibration(duration=duration, seed=s, fade_in=fade_in)
                 for s in seeds]
        arrays = [np.stack([getattr(p, f) for p in parts], axis=1)
                  for f in ("acceleration", "velocity", "displacement")]
        return signal.PlatformSignal(time=parts[0].time, acceleration=arrays[0],
                                     velocity=arrays[1], displacement=arrays[2], dt=parts[0].dt)

    grid = params.get_set("thesis_grid").to_array()
    initial = params.get_set("thesis_initial").to_array()
    # rows 0-4: the grid set with Sp scaled (a pair's nodes, vertical), row 5: the initial set
    # shaken along x, y and z at once, row 6: row 2 (the grid set itself) again, its signal as
    # a combined one
    thetas = np.repeat(grid[None], 7, axis=0)
    thetas[:5, names.PARAM_INDEX["Sp"]] *= np.array([0.8, 0.9, 1.0, 1.1, 1.2])
    thetas[5] = initial
    sig_z = signal.random_vibration(duration=0.5, seed=4, axis="z", fade_in=0.2)
    sig_xyz = combined(0.5, (5, 6, 7), 0.2)
    signals = [sig_z, sig_xyz, as_three_columns(sig_z)]
    which = [0, 0, 0, 0, 0, 1, 2]
    cfg = rollout.SimConfig(settle_time=0.5, chunk_size=8, sample_rate=100.0, devices=4)
    sim = rollout.Simulator(cfg)
    settled, t = sim.settle(thetas)
    segs, div = sim.excite_rows(thetas, settled, signals, which)
    try:
        sim.excite_rows(thetas, settled, [sig_z], which=[0, 1, 0, 0, 0, 0, 0])
        out_of_range = ""
    except ValueError as err:
        out_of_range = str(err)
    csim = mujoco_c.CSimulator(dataclasses.replace(cfg, devices=None))
    refs = [csim.simulate(th, signals[w]) for th, w in zip(thetas, which)]
    print("RESULT" + json.dumps(dict(
        segments=segs.tolist(), diverged=div.tolist(), settle_time=list(map(float, t)),
        ref_segments=[r.segments[0].tolist() for r in refs],
        ref_settle_time=[float(r.settle_time[0]) for r in refs],
        record=[sim.signal_record(s)[1].tolist() for s in signals[:2]],
        ref_platform=[np.asarray(refs[0].platform).tolist(), np.asarray(refs[5].platform).tolist()],
        out_of_range=out_of_range)))
""")


def test_sharded_mjx_rows_match_mujoco_c():
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
               + " --xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu", MJX_SHM_JAX_CACHE="off")
    proc = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                          env=env, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    out = json.loads(line[len("RESULT"):])
    segs, ref = np.array(out["segments"]), np.array(out["ref_segments"])
    assert segs.shape == ref.shape == (7, 50, 3, 6)
    np.testing.assert_allclose(out["settle_time"], out["ref_settle_time"], rtol=1e-12)
    for got, want in zip(out["record"], out["ref_platform"]):
        np.testing.assert_allclose(np.array(got), np.array(want).reshape(np.shape(got)),
                                   atol=1e-15)
    np.testing.assert_allclose(segs[..., :3], ref[..., :3], atol=_MJX_TOL_M)
    np.testing.assert_allclose(segs[..., 3:], ref[..., 3:], atol=_MJX_TOL_RAD)
    assert np.abs(ref).max() > 1e-4                                  # it did move
    assert not any(out["diverged"])
    # row 6 (on another device) is row 2 with its signal as a combined one: bit for bit
    np.testing.assert_array_equal(segs[6], segs[2])
    for d in range(2):                  # the combined row moves the pelvis along x and y
        assert np.abs(segs[5, :, 2, d]).max() > 3 * np.abs(segs[0, :, 2, d]).max()
    # the grid choice over the pair's nodes (rows 0-3, row 4 the incumbent) is the unsharded one
    score, score_ref = (np.abs(x[:5, :, 2, 2]).max(axis=1) for x in (segs, ref))
    assert choose(score[:-1], score[-1]) == choose(score_ref[:-1], score_ref[-1])
    assert np.ptp(score_ref) > 1e-3 * score_ref.max()              # the nodes differ
    assert "out of range" in out["out_of_range"]

"""Every corner of every Table 3-5 / 4-1 grid (with the thesis's other values, thesis_grid) runs
stably at the default 1 ms step; and `mjx-shm simulate` -> `mjx-shm gains` works end to end."""

import itertools

import numpy as np
import pandas as pd

from mjx_shm import cli
from mjx_shm.model import names, params
from mjx_shm.simulate.engines import native, rollout
from mjx_shm.simulate.physics import signal
from mjx_shm.sweep.config import load_config


def test_grid_corners_are_stable():
    cfg = load_config("sweeps/thesis.yaml")
    base = params.get_set("thesis_grid").to_array()
    jobs, labels = [], []
    for g in cfg.pairs:
        for s, d in itertools.product(g.stiffness.values[::len(g.stiffness.values) - 1],
                                      g.damping.values[::len(g.damping.values) - 1]):
            theta = base.copy()
            theta[names.PARAM_INDEX[g.stiffness.name]] = s
            theta[names.PARAM_INDEX[g.damping.name]] = d
            jobs.append((theta, g.motion))
            labels.append(f"{g.motion} {g.stiffness.name}={s} {g.damping.name}={d}")
    assert len(jobs) == 64
    # The native backend (equal to MuJoCo C to round-off, tests/test_native.py): all 64 rows
    # in one batch over the cores.
    sim = native.NativeSimulator(rollout.SimConfig(settle_time=0.5), threads=2)
    signals = [signal.random_vibration(duration=2.0, seed=0, fade_in=0.3,
                                       axis=names.motion_axis_letter(m)) for m in names.MOTIONS]
    which = [names.MOTIONS.index(m) for _, m in jobs]
    segs, diverged, _ = sim.simulate_rows(np.stack([t for t, _ in jobs]), signals, which)
    sim.close()
    results = [(bool(d), float(np.abs(s).max())) for d, s in zip(diverged, segs)]
    bad = [(lab, r) for lab, r in zip(labels, results) if r[0] or not r[1] < 0.3]
    assert not bad, bad
    assert max(r[1] for r in results) > 1e-3          # they moved


def test_simulate_then_gains_cli(tmp_path):
    ts = tmp_path / "ts.parquet"
    assert cli.main(["simulate", "--params", "thesis_grid", "--motion", "vertical",
                     "--duration", "6", "--settle-time", "0.5", "--backend", "native",
                     "--out", str(ts)]) == 0
    df = pd.read_parquet(ts)
    assert set(df["segment"].astype(str)) == {"head", "trunk", "pelvis", "platform"}
    assert set(df.loc[df["segment"] == "platform", "dof"].astype(str)) == {"z"}
    out = tmp_path / "gains.parquet"
    assert cli.main(["gains", str(ts), "--out", str(out), "--nperseg-seconds", "3"]) == 0
    g = pd.read_parquet(out)
    assert set(g["motion"]) == {"vertical"}
    pelvis_z = g[(g["segment"] == "pelvis") & (g["dof"] == "z") & (g["freq_hz"] < 1.0)]
    assert np.all(np.abs(pelvis_z["gain"] - 1.0) < 0.1)   # follows the seat at low frequency
    # A missing parameter file is a clear error (exit 2), not a traceback.
    assert cli.main(["simulate", "--params", str(tmp_path / "nope.yaml"), "--motion",
                     "vertical", "--out", str(tmp_path / "x.parquet")]) == 2

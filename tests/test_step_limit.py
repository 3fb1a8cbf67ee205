"""The time step's stability limit (`simulate.physics.stability`): computed from the springs and the
masses, checked against the simulation itself (MuJoCo C, the reference backend), and refused
before anything runs.

Reference: the MuJoCo C engine. Tolerance: the computed limit is within `LIMIT_RTOL` of the
step where the runs start to diverge (module docstring, bench/step_limit.py: measured
1.446-1.451 ms against 1.460 ms at thesis_grid), so a step `LIMIT_RTOL` below it runs and
one `LIMIT_RTOL` above it diverges.
"""

import pytest

from mjx_shm import cli
from mjx_shm.model import names, params
from mjx_shm.simulate.engines import mujoco_c, rollout
from mjx_shm.simulate.physics import signal, stability

LIMIT_RTOL = 0.03
# test_limit_matches_where_mujoco_diverges takes ~6-8 s on the 2-core machine: two short MuJoCo
# C runs, each with its own jit-compiled contact step (the step is a compile-time constant).


def _diverges(theta, dt: float, steps: int) -> bool:
    sim = mujoco_c.CSimulator(rollout.SimConfig(timestep=dt, sample_rate=1.0 / dt,
                                                settle_time=0.2))
    sig = signal.random_vibration(duration=steps * dt, dt=dt, seed=0, fade_in=0.05, axis="z")
    return bool(sim.simulate(theta, sig).diverged[0])


def test_limit_matches_where_mujoco_diverges(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)              # MuJoCo writes MUJOCO_LOG.TXT where it warns
    theta = params.get_set("thesis_grid").to_array()
    lim = stability.step_limit(theta)
    assert "Swy" in lim.spring                      # the waist's 80000 N m/rad decides
    # just above: a growth factor of ~1.6 per step, diverged within ~100 steps of shaking
    assert _diverges(theta, lim.limit * (1 + LIMIT_RTOL), 300)
    assert not _diverges(theta, lim.limit * (1 - LIMIT_RTOL), 600)


def test_limit_follows_the_stiffest_spring():
    # One spring on one inertia: 2 / sqrt(k (M^-1)_ii) when it dominates every other one.
    theta = params.get_set("thesis_grid").to_array()
    stiff = theta.copy()
    stiff[names.PARAM_INDEX["Snx"]] = 1e8
    lim = stability.step_limit(stiff)
    assert "Snx" in lim.spring
    soft = stability.step_limit(theta)
    # 100x the neck's stiffness of 1e6 (the docstring's row): the limit scales as 1/sqrt(k)
    assert lim.limit == pytest.approx(0.456e-3 / 10, rel=0.02)
    assert soft.limit > lim.limit


def test_a_long_step_is_refused_first_with_the_limit(tmp_path, capsys):
    out = tmp_path / "ts.parquet"
    code = cli.main(["simulate", "--params", "thesis_grid", "--motion", "vertical",
                     "--timestep", "0.01", "--sample-rate", "100", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "--timestep: 0.01 s is above the stability limit" in err and "0.00146 s" in err
    assert "diverged" not in err and not out.exists()

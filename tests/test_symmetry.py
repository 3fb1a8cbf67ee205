"""Left-right symmetry of the body and its use in the fit's Jacobian.

References: the MuJoCo C engine (`mujoco` backend, independent of the project's own step),
and analytic Jacobians of a toy problem.

Tolerances:
  INERT_RTOL = 1e-8: the largest change of a fore-aft or vertical gain, relative to that
    motion's largest gain, when a midline roll or yaw parameter is doubled (measured <= 3e-10
    with MuJoCo C over 4 s, <= 2e-14 with the native step: round-off of sums that are not
    exact mirror images, which seeds the antisymmetric modes).
  COUPLED_RTOL = 1e-6: the smallest such change for the hips' roll and yaw (measured ~2e-4),
    and for every parameter in lateral motion (measured >= 4e-4): far above round-off.
  JAC_ATOL = 1e-9: the fit's Jacobian with its blocks against the full central difference,
    absolute, on residuals of order 1e-2 (the full one differences round-off where the blocks
    give 0).
"""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names
from mjx_shm.model import params as params_lib
from mjx_shm.search import evaluate
from mjx_shm.search import least_squares as ls
from mjx_shm.search.space import LogSpace
from mjx_shm.simulate.engines import native
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation
from mjx_shm.sweep.fitting import GainsProblem, motion_blocks

INERT_RTOL = 1e-8
COUPLED_RTOL = 1e-6
JAC_ATOL = 1e-9

SHORT = SimSettings(timestep=0.001, duration=2.0, sample_rate=50.0, settle_time=0.5,
                    signal_seed=0, backend="mujoco")
THETA = params_lib.get_set("thesis_initial").to_array()
HIPS = ("Shx", "Dhx", "Shz", "Dhz")
needs_native = pytest.mark.skipif(native.compiler() is None,
                                  reason="no C compiler for the native backend")


def test_the_antisymmetric_parameters_are_the_midline_roll_and_yaw():
    assert set(names.ANTISYMMETRIC_PARAMS) == {
        "Swx", "Dwx", "Swz", "Dwz", "Strx", "Dtrx", "Strz", "Dtrz", "Snx", "Dnx", "Snz", "Dnz"}
    assert not set(HIPS) & set(names.ANTISYMMETRIC_PARAMS)
    assert set(names.SYMMETRIC_MOTIONS) == {"fore_aft", "vertical"}


def doubled(*params):
    """THETA with `params` doubled (+10, so a damping at 0 moves too)."""
    t = THETA.copy()
    for p in params:
        t[names.PARAM_INDEX[p]] = 2 * t[names.PARAM_INDEX[p]] + 10
    return t


def changes(settings, motions, rows):
    """Per motion: each row's largest gain change against THETA's (the motion's required
    dofs), relative to the motion's largest gain."""
    sim = Simulation(settings)
    try:
        welch = evaluate.welch_for(settings)
        out = {}
        for motion, resp in zip(motions, sim.run_many([(m, np.array([THETA, *rows]))
                                                       for m in motions])):
            assert not np.any(resp.diverged)
            g = np.asarray(evaluate.responses_to_gains(resp, welch).gain)
            g = g[:, :, np.isin(names.DOFS, names.REQUIRED_DOFS[motion])]
            out[motion] = np.nanmax(np.abs(g[1:] - g[0]).reshape(len(rows), -1), axis=1) \
                / np.nanmax(np.abs(g[0]))
        return out
    finally:
        sim.close()


@pytest.fixture(scope="module")
def mujoco_changes():
    """MuJoCo C (244 us a step, so few rows): the 12 midline parameters doubled together,
    then each hip parameter alone; the symmetric motions."""
    return changes(SHORT, names.SYMMETRIC_MOTIONS,
                   [doubled(*names.ANTISYMMETRIC_PARAMS)] + [doubled(p) for p in HIPS])


@pytest.mark.parametrize("motion", names.SYMMETRIC_MOTIONS)
def test_midline_roll_and_yaw_do_not_move_the_symmetric_motions(mujoco_changes, motion):
    assert mujoco_changes[motion][0] <= INERT_RTOL, mujoco_changes[motion][0]


@pytest.mark.parametrize("motion", names.SYMMETRIC_MOTIONS)
def test_the_hips_roll_and_yaw_do_move_them(mujoco_changes, motion):
    for p, c in zip(HIPS, mujoco_changes[motion][1:]):
        assert c > COUPLED_RTOL, (motion, p, c)


@needs_native
def test_each_alone_leaves_them_and_moves_lateral_motion():
    """The native step (MuJoCo C to 3e-15 over 1 s, tests/test_native.py), each parameter
    alone in every motion."""
    moved = names.ANTISYMMETRIC_PARAMS + HIPS
    got = changes(dataclasses.replace(SHORT, backend="native"), names.MOTIONS,
                  [doubled(p) for p in moved])
    for k, p in enumerate(moved):
        assert got["lateral"][k] > COUPLED_RTOL, (p, got["lateral"][k])
        for motion in names.SYMMETRIC_MOTIONS:
            if p in names.ANTISYMMETRIC_PARAMS:
                assert got[motion][k] <= INERT_RTOL, (motion, p, got[motion][k])
            else:
                assert got[motion][k] > COUPLED_RTOL, (motion, p, got[motion][k])


# --- The blocks in the central difference: a toy problem with an analytic Jacobian. -------

class TwoBlocks:
    """Residuals r0 = (u0 - 1, u0 u1) depend on u0 and u1, r1 = (u1 + u2^2, 3 u2) on u1 and u2;
    `blocks` says so (u2 cannot move r0, u0 cannot move r1). Records every row it is asked
    for and the blocks it is asked to give."""

    space = LogSpace.of(("Sp", "Ds", "Sto"))
    blocks = ls.Blocks(rows=np.array([[1, 1, 0, 0], [0, 0, 1, 1]], bool),
                       moves=np.array([[1, 1, 0], [0, 1, 1]], bool))

    def __init__(self):
        self.asked = []

    @staticmethod
    def residuals(u):
        return np.stack([u[:, 0] - 1, u[:, 0] * u[:, 1], u[:, 1] + u[:, 2] ** 2, 3 * u[:, 2]],
                        axis=1)

    def evaluate(self, u, fit, need=None):
        u = np.asarray(u, float)
        need = np.ones((len(u), 2), bool) if need is None else np.asarray(need, bool)
        self.asked.append((u.copy(), need.copy()))
        r = self.residuals(u)
        r = np.where(np.repeat(need, 2, axis=1), r, np.nan)          # what was not asked
        crit = np.sum(np.nan_to_num(r) ** 2, axis=1)
        return ls.Evaluation(r, crit, np.zeros(len(u), bool))

    @staticmethod
    def jacobian(u):
        u0, u1, u2 = u
        return np.array([[1, 0, 0], [u1, u0, 0], [0, 1, 2 * u2], [0, 0, 3]], float)


def test_blocks_give_the_analytic_jacobian_without_the_rows_they_do_not_need():
    p = TwoBlocks()
    u = np.array([[0.3, -0.7, 1.1], [1.5, 0.2, -0.4]])
    centre, jac, bad = ls.central_difference(p.evaluate, u, 1e-4, blocks=p.blocks)
    for k in range(2):
        np.testing.assert_allclose(jac[k], TwoBlocks.jacobian(u[k]), rtol=1e-7, atol=1e-9)
        # the entries the blocks rule out are exactly 0, not round-off
        assert jac[k][0:2, 2].tolist() == [0.0, 0.0] and jac[k][2:4, 0].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(centre.residuals, TwoBlocks.residuals(u), rtol=0, atol=0)
    assert not bad.any()
    (rows, need), = p.asked
    assert len(rows) == 2 * 7                      # every row needs a block here
    moved = np.argmax(np.abs(rows - np.repeat(u, 7, axis=0)) > 0, axis=1)
    changed = np.any(np.abs(rows - np.repeat(u, 7, axis=0)) > 0, axis=1)
    # a row differencing u0 asks for block 0 only, u2 for block 1 only, u1 for both
    for j, want in ((0, [True, False]), (1, [True, True]), (2, [False, True])):
        assert (need[changed & (moved == j)] == want).all()
    assert need[~changed].all()                    # the centres give every block


def test_columns_not_free_are_zero_and_not_simulated():
    p = TwoBlocks()
    u = np.array([[0.3, -0.7, 1.1]])
    free = np.array([True, False, True])
    _, jac, _ = ls.central_difference(p.evaluate, u, 1e-4, free=free)
    np.testing.assert_allclose(jac[0][:, free], TwoBlocks.jacobian(u[0])[:, free], rtol=1e-7,
                               atol=1e-9)
    assert np.all(jac[0][:, 1] == 0)
    (rows, _), = p.asked
    assert len(rows) == 1 + 2 * 2
    assert np.all(rows[:, 1] == u[0, 1])           # u1 was never moved


def test_a_fit_with_blocks_follows_the_same_path():
    """Levenberg-Marquardt on the toy problem with and without its blocks: the same
    iterates (the blocks change only which rows are asked for)."""
    lo, hi = TwoBlocks.space.u_bounds()
    target = lo + 0.6 * (hi - lo)

    class Shifted(TwoBlocks):
        @staticmethod
        def residuals(u):
            return TwoBlocks.residuals(u) - TwoBlocks.residuals(target[None])

    class ShiftedPlain(Shifted):
        blocks = None

    settings = ls.LeastSquaresSettings(iterations=30, prefit_starts=0, surrogate_steps=0,
                                       noise_draws=0)
    u0 = lo + 0.45 * (hi - lo)
    a = ls.fit(Shifted(), u0, settings)
    b = ls.fit(ShiftedPlain(), u0, settings)
    np.testing.assert_allclose(a.best_u, b.best_u, rtol=0, atol=1e-12)
    assert a.criterion[0] < 1e-12
    assert a.n_rows <= b.n_rows


# --- The sweep's problem: blocks by motion, the same Jacobian as without them. ------------

@needs_native
def test_the_sweep_problem_jacobian_equals_the_full_one():
    settings = dataclasses.replace(SHORT, backend="native", duration=2.0, settle_time=0.3)
    df, meta = evaluate.synthesize_table(THETA, settings, 0, 0.0, "thesis_initial")
    ref = reference_lib.Reference(table=reference_lib.validate_reference(df), synthetic=True,
                                  meta=meta)
    space = LogSpace.of(("Sp", "Swx", "Dnz", "Shx"))
    motions = ("vertical", "lateral", "fore_aft")
    sim = Simulation(settings)
    try:
        problem = GainsProblem(evaluate.SimEvaluator(settings, ref, simulation=sim), space,
                               THETA, [ref], [0], motions, "new")
        blocks = problem.blocks
        assert blocks.moves.tolist() == [
            [True, False, False, True], [True, True, True, True], [True, False, False, True]]
        np.testing.assert_array_equal(blocks.rows.sum(axis=0), 1)
        u = space.to_u(space.clip_theta(space.free_of(THETA)))[None] + 0.05
        before = problem.n_simulated
        centre_b, jac_b, _ = ls.central_difference(problem.evaluate, u, 0.005, blocks=blocks)
        with_blocks = problem.n_simulated - before
        before = problem.n_simulated
        centre, jac, _ = ls.central_difference(problem.evaluate, u, 0.005)
        full = problem.n_simulated - before
    finally:
        sim.close()
    np.testing.assert_array_equal(centre_b.residuals, centre.residuals)
    np.testing.assert_allclose(jac_b, jac, rtol=0, atol=JAC_ATOL)
    assert np.abs(jac).max() > 1e-3                 # a Jacobian that is not all round-off
    # the 2 midline parameters' 4 rows are simulated in lateral motion alone
    assert full == 9 * 3 and with_blocks == full - 4 * 2


def test_motion_blocks_rule_out_only_midline_roll_and_yaw_in_the_symmetric_motions():
    class Layout:                                  # what motion_blocks reads of a layout
        channels = pd.DataFrame({"motion": ["vertical"] * 3 + ["lateral"] * 2})

    b = motion_blocks(Layout(), ("vertical", "lateral"), LogSpace.of(("Sp", "Ds", "Strz")))
    assert b.rows.tolist() == [[True] * 3 + [False] * 2, [False] * 3 + [True] * 2]
    assert b.moves.tolist() == [[True, True, False], [True, True, True]]

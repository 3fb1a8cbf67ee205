"""Original (Eqs 3.2-3.7) and new (Eqs 6.1-6.4) criteria: zeros, known perturbations, worked examples."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_shm.criterion import criteria
from mjx_shm.model import names

X, Y, Z, ROLL, PITCH, YAW = range(6)
HEAD, TRUNK, PELVIS = range(3)


def _ref(freqs, value=1.0):
    return np.full((3, 6, len(freqs)), value)                       # (S, D, F)


@pytest.mark.parametrize("name", ["original", "new"])
@pytest.mark.parametrize("motion", names.MOTIONS)
def test_zero_for_identical_gains(name, motion):
    freqs = np.arange(1, 101) * 0.1
    ref = np.random.default_rng(0).uniform(0.5, 2.0, (3, 6, 100))
    crit = criteria.get_criterion(name)(np.stack([ref, ref]), ref, freqs, motion)
    assert crit.shape == (2,)
    np.testing.assert_array_equal(crit, 0.0)


@pytest.mark.parametrize("motion,k", [("fore_aft", 2), ("lateral", 3), ("vertical", 1)])
def test_uniform_relative_perturbation(motion, k):
    # G_ex = c everywhere, G_md = c (1 + delta) on every required gain; f <= 1 Hz so Eq 3.4
    # divides by 1. Original: G_rel = c (1 + g_ref), e_n = -delta / (1 + g_ref) for each of the
    # k gains, summed: k delta / (1 + g_ref). New: each e_n = (c delta)^2 / c = c delta^2,
    # summed over k gains, averaged over S x F points: sqrt(k c) delta.
    c, delta, g_ref = 2.0, 0.1, 0.5
    freqs = np.array([0.4, 0.7, 1.0])
    ref = _ref(freqs, c)
    model = ref.copy()
    for dof in names.REQUIRED_DOFS[motion]:
        model[:, names.DOFS.index(dof)] *= 1 + delta
    model = model[None]                                            # (1, S, D, F)
    orig = criteria.original_criterion(model, ref, freqs, motion, g_ref=g_ref)
    np.testing.assert_allclose(orig, [k * delta / (1 + g_ref)], rtol=1e-12)
    new = criteria.new_criterion(model, ref, freqs, motion)
    np.testing.assert_allclose(new, [np.sqrt(k * c) * delta], rtol=1e-12)


def _vertical_example():
    """Vertical motion, bins 0.5, 2 and 10 Hz (10 Hz outside the (0, 8] band).

    Reference z gain: head (1.0, 2.0, 0.5), trunk and pelvis 1. The model equals it except
    head z: 1.5 at 0.5 Hz, 1.0 at 2 Hz, and 50 at 10 Hz (outside the band, must not count).
    """
    freqs = np.array([0.5, 2.0, 10.0])
    ref = _ref(freqs)
    ref[HEAD, Z] = [1.0, 2.0, 0.5]
    model = ref.copy()
    model[HEAD, Z] = [1.5, 1.0, 50.0]
    return model[None], ref, freqs


def test_original_worked_example():
    model, ref, freqs = _vertical_example()
    # Eq 3.2, g_ref = 1: mean head G_ex over [0.3, 100] Hz = (1 + 2 + 0.5) / 3 = 7/6,
    #   G_rel(0.5) = 1 + 7/6 = 13/6,  G_rel(2) = 2 + 7/6 = 19/6.
    # Eq 3.3-3.4: e(0.5) = (1 - 1.5) / (13/6) / max(0.25, 1) = -3/13,
    #             e(2)   = (2 - 1) / (19/6) / max(4, 1)      =  3/38.
    # Eq 3.7: rms over 2 band bins x 3 segments (trunk, pelvis errors 0).
    expected = np.sqrt(((3 / 13) ** 2 + (3 / 38) ** 2) / 6)
    got = criteria.original_criterion(model, ref, freqs, "vertical")
    np.testing.assert_allclose(got, [expected], rtol=1e-12)
    # g_ref = 0: G_rel = |G_ex|: e(0.5) = -0.5, e(2) = 0.5 / 4 = 0.125
    got0 = criteria.original_criterion(model, ref, freqs, "vertical", g_ref=0.0)
    np.testing.assert_allclose(got0, [np.sqrt((0.25 + 0.125**2) / 6)], rtol=1e-12)


def test_new_worked_example():
    model, ref, freqs = _vertical_example()
    # Eq 6.1: e(0.5) = (1 - 1.5)^2 / 1 = 0.25,  e(2) = (2 - 1)^2 / 2 = 0.5;
    # Eq 6.4: N = 2 band bins x 3 segments = 6 -> sqrt(0.75 / 6).
    got = criteria.new_criterion(model, ref, freqs, "vertical")
    np.testing.assert_allclose(got, [np.sqrt(0.75 / 6)], rtol=1e-12)


def test_original_cancellation_flaw():
    # Fore-aft: x gain too high and pitch gain too low by the same relative amount. Eq 3.5
    # sums the signed errors before squaring, so rms(e1 + e5) = 0: the original criterion
    # calls this model perfect. The new criterion (Eq 6.2) sums squares and does not.
    freqs = np.array([0.5, 1.0])
    ref = _ref(freqs)
    model = ref.copy()
    model[:, X] *= 1.2
    model[:, PITCH] *= 0.8
    orig = criteria.original_criterion(model[None], ref, freqs, "fore_aft")
    new = criteria.new_criterion(model[None], ref, freqs, "fore_aft")
    np.testing.assert_allclose(orig, [0.0], atol=1e-15)
    np.testing.assert_allclose(new, [np.sqrt(2 * 0.2**2)], rtol=1e-12)


def test_only_required_gains_and_band_count():
    freqs = np.array([0.5, 1.0, 20.0])
    ref = _ref(freqs)
    model = np.stack([ref] * 4)
    model[0, :, Z] = 7.0                                           # not required in fore_aft
    model[1, :, X, 2] = np.nan                                     # outside the band
    model[2, TRUNK, PITCH, 1] = np.nan                             # required, in band: diverged
    model[3, :, ROLL] = np.inf                                     # not required
    for fn in criteria.CRITERIA.values():
        np.testing.assert_array_equal(fn(model, ref, freqs, "fore_aft"), [0.0, 0.0, np.inf, 0.0])


def test_jit_and_batching():
    rng = np.random.default_rng(1)
    freqs = np.arange(1, 81) * 0.1
    ref = rng.uniform(0.5, 2.0, (3, 6, 80))
    model = ref[None] * rng.uniform(0.8, 1.2, (5, 3, 6, 80))
    for fn in criteria.CRITERIA.values():
        eager = fn(model, ref, freqs, "lateral")
        jitted = jax.jit(functools.partial(fn, motion="lateral"))(model, ref, jnp.asarray(freqs))
        one_by_one = jax.vmap(lambda m: fn(m[None], ref, freqs, "lateral")[0])(model)
        np.testing.assert_allclose(jitted, eager, rtol=1e-12)
        np.testing.assert_allclose(one_by_one, eager, rtol=1e-12)
        assert np.all(np.asarray(eager) > 0)


def test_new_criterion_guards_zero_reference():
    freqs = np.array([0.5, 1.0])
    ref = _ref(freqs)
    ref[PELVIS, Z, 0] = 0.0
    same = criteria.new_criterion(ref[None], ref, freqs, "vertical")
    np.testing.assert_array_equal(same, [0.0])
    model = ref.copy()
    model[PELVIS, Z, 0] = 1e-3
    # (1e-3)^2 / GEX_FLOOR over 2 bins x 3 segments: finite and large
    got = criteria.new_criterion(model[None], ref, freqs, "vertical")
    np.testing.assert_allclose(got, [np.sqrt(1e-6 / criteria.GEX_FLOOR / 6)], rtol=1e-12)


def test_errors():
    freqs = np.array([0.5, 1.0])
    ref = _ref(freqs)
    with pytest.raises(ValueError, match="original, new"):
        criteria.get_criterion("rmse")
    with pytest.raises(ValueError, match="unknown motion"):
        criteria.new_criterion(ref[None], ref, freqs, "yaw")
    with pytest.raises(ValueError, match=r"expected model_gain \(B, 3, 6, F\)"):
        criteria.new_criterion(ref, ref, freqs, "vertical")
    with pytest.raises(ValueError, match="no frequency bins in the band"):
        criteria.original_criterion(ref[None], ref, freqs, "vertical", band=(2.0, 8.0))

"""Parameter sets, grids and the parameter -> model mapping (Wu 2022, Tables 2-4..4-1)."""

import contextlib
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_shm import cli
from mjx_shm.model import builder, names
from mjx_shm.model.params import (
    GRID_TABLE, GRID_TABLE_PRINTED, SETS, FixedParams, ParamMap, Params, apply_params_mj,
    apply_params_mjx, contact_coefficients, get_set, grid_values,
)

# Table 4-1 typed from the thesis: name -> (initial, outcome, lower, upper).
TABLE_4_1 = {
    "Swx": (10000, 500, 250, 100000), "Dwx": (10, 0, 0, 200),
    "Swy": (50000, 80000, 1000, 100000), "Dwy": (10, 0, 0, 100),
    "Swz": (50, 50, 100, 1000), "Dwz": (10, 10, 0, 100),
    "Strx": (10000, 40000, 1000, 100000), "Dtrx": (10, 0, 0, 300),
    "Stry": (10000, 3000, 1000, 100000), "Dtry": (10, 0, 0, 500),
    "Strz": (20, 60, 10, 1000), "Dtrz": (10, 300, 0, 300),
    "Shx": (100, 60000, 1000, 100000), "Dhx": (20, 50, 0, 100),
    "Shy": (2000, 2000, 1000, 10000), "Dhy": (20, 0, 0, 75),
    "Shz": (2000, 2000, 1000, 100000), "Dhz": (20, 20, 0, 100),
    "Snx": (8000, 8000, 100, 10000), "Dnx": (20, 20, 0, 100),
    "Sny": (2000, 9000, 100, 10000), "Dny": (2, 50, 0, 100),
    "Snz": (50, 1000, 10, 10000), "Dnz": (50, 40, 0, 80),
    "Swt": (200000, 50000, 10000, 50000), "Dwt": (5, 0, 0, 200),
    "Sp": (80000, 95000, 60000, 100000), "Ds": (950, 750, 0, 2000),
    "Sto": (100000, 40000, 10000, 100000), "Dsb": (800, 1600, 0, 2000),
    "Sth": (1000, 10000, 10000, 100000), "Dss": (950, 1000, 0, 1250),
}
# Table 3-2 (manual tuning).
TABLE_3_2 = {"Swx": 10000, "Dwx": 10, "Swy": 50000, "Dwy": 10, "Swz": 50, "Dwz": 10}
# Table 3-4: name -> (initial, final value of gradient search); rows Swx..Dhz only.
TABLE_3_4 = {
    "Swx": (10000, 9999.9984), "Dwx": (10, 10.002203), "Swy": (50000, 49999.9554),
    "Dwy": (10, 9.91234901), "Swz": (50, 49.992981), "Dwz": (10, 9.9992664),
    "Strx": (10000, 9999.9991), "Dtrx": (10, 9.9965969), "Stry": (10000, 10000),
    "Dtry": (10, 10), "Strz": (20, 19.996525), "Dtrz": (10, 9.9946786),
    "Shx": (100, 99.508663), "Dhx": (20, 19.915477), "Shy": (2000, 1997.5683),
    "Dhy": (20, 19.749846), "Shz": (2000, 1999.9991), "Dhz": (20, 19.999547),
}


def test_bundled_sets_equal_the_thesis_tables():
    assert SETS == ("thesis_initial", "thesis_manual", "thesis_gradient", "thesis_grid")
    initial = {n: v[0] for n, v in TABLE_4_1.items()}
    assert get_set("thesis_initial").to_dict() == initial
    assert get_set("thesis_grid").to_dict() == {n: v[1] for n, v in TABLE_4_1.items()}
    assert get_set("thesis_manual").to_dict() == initial | TABLE_3_2
    assert get_set("thesis_manual") == get_set("thesis_initial")  # Table 3-2 = Table 4-1 initial
    assert all(initial[n] == v[0] for n, v in TABLE_3_4.items())
    assert get_set("thesis_gradient").to_dict() == initial | {n: v[1] for n, v in TABLE_3_4.items()}
    assert list(get_set("thesis_grid").to_dict()) == list(names.PARAM_NAMES)
    with pytest.raises(ValueError, match="nope"):
        get_set("nope")


def test_fixed_parameters_table_2_5():
    f = FixedParams()
    assert (f.ankle_stiffness, f.knee_stiffness) == (497.0, 1500.0)
    assert (f.feet_stiffness, f.feet_damping) == (19843.0, 3.0)
    assert (f.knee_damping, f.ankle_damping) == (5.0, 5.0)
    assert f.backrest_friction == 0.8


def test_unknown_and_negative_values_are_rejected(tmp_path):
    base = get_set("thesis_grid")
    with pytest.raises(ValueError, match="'Sxx'"):
        Params.from_dict({"Sxx": 1.0}, base=base)
    with pytest.raises(ValueError, match="'Sxx'"):
        base.replace(Sxx=1.0)
    with pytest.raises(ValueError, match="Dwy"):
        base.replace(Dwy=-1.0)
    with pytest.raises(ValueError, match="Sp"):
        Params.from_array(np.where(np.arange(32) == names.PARAM_INDEX["Sp"], -5.0, 1.0))
    with pytest.raises(ValueError, match="missing"):
        Params.from_dict({"Swx": 1.0})
    bad = tmp_path / "bad.yaml"
    bad.write_text("Swx: 1.0\nbogus: 2.0\n")
    with pytest.raises(ValueError, match="'bogus'"):
        Params.from_yaml(bad, base=base)
    bad.write_text("Snz: -3\n")
    with pytest.raises(ValueError, match="Snz"):
        Params.from_yaml(bad, base=base)


def test_array_round_trip():
    p = get_set("thesis_gradient")
    theta = p.to_array()
    assert theta.shape == (32,) and theta.dtype == np.float64
    assert Params.from_array(theta) == p
    assert theta[names.PARAM_INDEX["Shy"]] == 1997.5683


def test_cli_params_yaml_round_trip(tmp_path):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["params", "thesis_grid"]) == 0
    text = out.getvalue()
    assert "Swt: 50000.0  # N/m" in text and "Dwx: 0.0  # N m s/rad" in text
    path = tmp_path / "grid.yaml"
    path.write_text(text)
    assert Params.from_yaml(path) == get_set("thesis_grid")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        cli.main(["params", "thesis_gradient"])
    assert Params.from_yaml_text(out.getvalue()) == get_set("thesis_gradient")


def test_grid_values_documented_nodes():
    np.testing.assert_array_equal(
        grid_values("Swy"), [*range(1000, 10001, 1000), *range(20000, 100001, 10000)])
    np.testing.assert_array_equal(
        grid_values("Swx"),
        [250, 500, 750, *range(1000, 10001, 1000), *range(20000, 100001, 10000)])
    np.testing.assert_array_equal(
        grid_values("Sny"), [*range(100, 1001, 100), *range(2000, 10001, 1000)])
    np.testing.assert_array_equal(grid_values("Swz"), range(100, 1001, 100))  # read as 100
    np.testing.assert_array_equal(grid_values("Dwz"), [0, 100])
    assert GRID_TABLE_PRINTED["Swz"] == (100, 1000, (1000,))  # printed: does not divide 900
    for name in names.PARAM_NAMES:
        nodes = grid_values(name)
        assert nodes[0] == TABLE_4_1[name][2] and nodes[-1] == TABLE_4_1[name][3], name
        assert np.all(np.diff(nodes) > 0)


def test_grid_table_covers_table_4_1_bounds():
    assert set(GRID_TABLE) == set(names.PARAM_NAMES)
    for name, (lower, upper, _) in GRID_TABLE.items():
        assert (lower, upper) == TABLE_4_1[name][2:], name
    # Grid outcomes lie on grid nodes, except the pairs the search left at their
    # (off-grid) initial values.
    off_grid = {n for n, v in TABLE_4_1.items() if v[1] not in grid_values(n)}
    assert off_grid == {"Swz", "Dwz", "Dhz", "Dnx"}
    assert all(TABLE_4_1[n][0] == TABLE_4_1[n][1] for n in off_grid)


def _random_thetas(n, seed=0):
    return np.random.default_rng(seed).uniform(1.0, 1e4, size=(n, 32))


@pytest.mark.parametrize("waist_translation", [True, False])
def test_apply_params_mjx_vmapped_matches_mujoco(waist_translation):
    from mujoco import mjx

    m = builder.load_model(waist_translation=waist_translation)
    pmap = ParamMap.from_model(m)
    mx = mjx.put_model(m)
    assert ParamMap.from_model(mx) == pmap
    thetas = _random_thetas(4)
    batched = jax.vmap(lambda t: apply_params_mjx(mx, t, pmap))(jnp.asarray(thetas))
    for i, theta in enumerate(thetas):
        mi = builder.load_model(waist_translation=waist_translation)
        apply_params_mj(mi, theta)
        np.testing.assert_array_equal(np.asarray(batched.jnt_stiffness[i]), mi.jnt_stiffness)
        np.testing.assert_array_equal(np.asarray(batched.dof_damping[i]), mi.dof_damping)
    # Spot checks of the mapping itself.
    theta = thetas[0]
    jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
    apply_params_mj(m, theta)
    for side in "rl":
        assert m.jnt_stiffness[jid(f"hip_{side}_rz")] == theta[names.PARAM_INDEX["Shz"]]
        assert m.dof_damping[m.jnt_dofadr[jid(f"hip_{side}_rx")]] == theta[names.PARAM_INDEX["Dhx"]]
        assert m.jnt_stiffness[jid(f"knee_{side}_ry")] == 1500.0  # fixed, untouched
    assert m.jnt_stiffness[jid(names.FREE_JOINT)] == 0.0
    if waist_translation:
        assert m.jnt_stiffness[jid("waist_tz")] == theta[names.PARAM_INDEX["Swt"]]
    else:
        assert names.PARAM_INDEX["Swt"] not in pmap.stiff_param


def test_contact_coefficients_order_and_batching():
    thetas = _random_thetas(3)
    k, c = contact_coefficients(jnp.asarray(thetas))
    assert k.shape == c.shape == (3, 7)
    ix = names.PARAM_INDEX
    want_k = np.stack([thetas[:, ix["Sp"]], thetas[:, ix["Sto"]], thetas[:, ix["Sto"]],
                       thetas[:, ix["Sth"]], thetas[:, ix["Sth"]],
                       np.full(3, 19843.0), np.full(3, 19843.0)], axis=-1)
    want_c = np.stack([thetas[:, ix["Ds"]], thetas[:, ix["Dsb"]], thetas[:, ix["Dsb"]],
                       thetas[:, ix["Dss"]], thetas[:, ix["Dss"]],
                       np.full(3, 3.0), np.full(3, 3.0)], axis=-1)
    np.testing.assert_array_equal(k, want_k)
    np.testing.assert_array_equal(c, want_c)
    k1, _ = jax.jit(contact_coefficients)(jnp.asarray(thetas[0]))
    assert k1.shape == (7,)
    np.testing.assert_array_equal(k1, want_k[0])

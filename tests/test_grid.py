"""Grids: the multi-resolution rule of Table 3-5, validation, node order, refinement."""

import importlib.util

import numpy as np
import pytest

from mjx_shm.search.grid import Axis, GridError, PairGrid, range_values

HAVE_PARAMS = importlib.util.find_spec("mjx_shm.model.params") is not None


def test_multi_resolution_rule():
    swy = Axis.from_range("Swy", 1000, 100000, (1000, 10000))
    expected = list(range(1000, 10001, 1000)) + list(range(20000, 100001, 10000))
    assert swy.values == tuple(map(float, expected))
    swx = Axis.from_range("Swx", 250, 100000, (250, 1000, 10000))
    assert len(swx) == 3 + 9 + 10 and swx.values[:4] == (250.0, 500.0, 750.0, 1000.0)
    assert len(Axis.from_range("Sp", 60000, 100000, 5000)) == 9


def test_relative_tolerance_and_exact_ends():
    v = range_values("Dwt", 0.0, 0.3, 0.1)          # 0.3 / 0.1 = 2.9999999999999996
    assert len(v) == 4 and v[-1] == 0.3
    assert Axis.from_range("Dwt", 5, 5, 25).values == (5.0,)   # a fixed parameter


@pytest.mark.parametrize("args, field, text", [
    (("Swt", 50000, 10000, 10000), "upper", "reversed"),
    (("Swt", -10, 100, 10), "lower", "negative"),
    (("Swt", 0, 100, 0), "resolution", "positive"),
    (("Swt", 0, 100, -5), "resolution", "positive"),
    (("Swz", 100, 1000, 1000), "resolution", "does not divide"),
    (("Swy", 1000, 100000, (1000, 3000)), "resolution", "does not divide"),
    (("Swy", 1000, 100000, (10000, 1000)), "resolution", "increase"),
    (("Swy", 1000, 5000, (1000, 10000)), "resolution", "inside"),
    (("Sx", 0, 100, 10), None, "unknown parameter"),
])
def test_validation_errors(args, field, text):
    with pytest.raises(GridError, match=text) as err:
        Axis.from_range(*args)
    assert args[0] in str(err.value) and err.value.field == field
    assert isinstance(err.value, ValueError)


def test_explicit_values():
    assert Axis.from_values("Swx", [10000, 500, 2000]).values == (500.0, 2000.0, 10000.0)
    for bad, text in (([1, 1], "increase"), ([-1, 2], "negative"), ([], "no values"),
                      ([1, np.nan], "finite")):
        with pytest.raises(GridError, match=text):
            Axis.from_values("Swx", bad)


def test_nodes_are_stiffness_major():
    g = PairGrid("vertical", Axis.from_values("Sp", [1, 2, 3]), Axis.from_values("Ds", [10, 20]))
    assert g.shape == (3, 2) and g.size == 6 and g.label == "Sp/Ds"
    np.testing.assert_array_equal(g.nodes(), [[1, 10], [1, 20], [2, 10], [2, 20], [3, 10], [3, 20]])
    with pytest.raises(GridError, match="motion"):
        PairGrid("up", g.stiffness, g.damping)


def test_boundary_notes():
    g = PairGrid("vertical", Axis.from_values("Swt", [1e4, 3e4, 5e4]),
                 Axis.from_values("Dwt", [0, 100, 200]))
    assert g.boundary(3e4, 100) == ()
    assert any("upper" in n for n in g.boundary(5e4, 100))
    assert len(g.boundary(1e4, 0)) == 2
    assert "below" in g.boundary(5e3, 100)[0]
    fixed = PairGrid("vertical", Axis.from_values("Swt", [3e4]), g.damping)
    assert fixed.boundary(3e4, 100) == ()


def test_refine_halves_step_around_best_within_bounds():
    a = Axis.from_values("Sp", [0, 10, 20, 30])
    assert a.refine_around(10).values == (0, 5, 10, 15, 20, 30)
    assert a.refine_around(10).refine_around(10).values == (0, 5, 7.5, 10, 12.5, 15, 20, 30)
    assert a.refine_around(30).values == (0, 10, 20, 25, 30)       # edge: no point beyond
    assert a.refine_around(12).values == (0, 10, 11, 12, 16, 20, 30)   # off-node best kept
    assert a.refine_around(40) == a                                  # outside: unchanged
    g = PairGrid("vertical", a, Axis.from_values("Ds", [0, 100])).refine_around((30, 0))
    assert g.shape == (5, 3) and g.stiffness.upper == 30 and g.damping.values == (0, 50, 100)


@pytest.mark.skipif(not HAVE_PARAMS, reason="mjx_shm.model.params not available")
def test_same_rule_as_bundled_table():
    from mjx_shm.model import names, params

    for name in names.PARAM_NAMES:
        if name in params.GRID_TABLE:
            lo, hi, res = params.GRID_TABLE[name]
            np.testing.assert_array_equal(Axis.from_range(name, lo, hi, res).array,
                                          params.grid_values(name), err_msg=name)

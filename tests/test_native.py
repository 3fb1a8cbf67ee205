"""The native CPU backend (simulate/engines/native.py, codegen.py) against the MuJoCo C reference.

The reference is `mujoco_c.CSimulator`: MuJoCo's own `mj_step1`/`mj_step2` with the contact
law evaluated in float64 between them. The native step is the fused scalar program written as
C, so equality to round-off checks the generated code, the loops and the tree dynamics at once.
"""

from __future__ import annotations

import ctypes
import math
import subprocess

import numpy as np
import pytest

from mjx_shm.model import params
from mjx_shm.model import names
from mjx_shm.simulate import backend
from mjx_shm.simulate.engines import mujoco_c, native
from mjx_shm.simulate.engines.rollout import SimConfig
from mjx_shm.simulate.physics import codegen, signal

# Largest allowed difference of the responses (m, rad) after 1 s of shaking (issue 21: 1e-9).
AGREEMENT = 1e-9
# Generated C against NumPy on the same float64 inputs (relative).
CODEGEN_RTOL = 1e-14

pytestmark = pytest.mark.skipif(native.compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def config():
    return SimConfig(settle_time=1.0)


@pytest.fixture(scope="module")
def nat(config):
    sim = native.NativeSimulator(config, threads=2)
    yield sim
    sim.close()


@pytest.fixture(scope="module")
def ref(config):
    return mujoco_c.CSimulator(config)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_native_equals_mujoco_c_over_one_second(nat, ref, axis):
    """1 s of each seat motion, thesis_initial: responses equal to AGREEMENT, same settle
    time; the body is really shaken (responses well above the tolerance)."""
    theta = params.get_set("thesis_initial").to_array()
    sig = signal.random_vibration(duration=1.0, axis=axis, seed=7)
    got, want = nat.simulate(theta, sig), ref.simulate(theta, sig)
    assert not got.diverged[0] and not want.diverged[0]
    np.testing.assert_array_equal(got.settle_time, want.settle_time)
    np.testing.assert_array_equal(got.time, want.time)
    np.testing.assert_array_equal(got.platform, want.platform)
    assert np.abs(want.segments).max() > 1e3 * AGREEMENT
    np.testing.assert_allclose(got.segments, want.segments, rtol=0, atol=AGREEMENT)


def test_rows_in_parallel_equal_rows_alone(nat):
    """A batch over threads, mixed signals and parameter sets: each row equals its own run."""
    sets = [params.get_set(n).to_array() for n in ("thesis_initial", "thesis_grid")]
    sigs = [signal.random_vibration(duration=0.5, axis=a, seed=1, fade_in=0.2) for a in "xz"]
    thetas = np.stack([sets[0], sets[1], sets[1], sets[0]])
    which = np.array([0, 1, 0, 1])
    segs, div, t = nat.simulate_rows(thetas, sigs, which)
    assert segs.shape[0] == 4 and not div.any()
    for i in range(4):
        alone = nat.simulate(thetas[i], sigs[which[i]])
        np.testing.assert_array_equal(segs[i], alone.segments[0])
        assert t[i] == alone.settle_time[0]


def test_diverging_row_is_flagged_like_the_reference(nat, ref):
    """A seat-pan stiffness far beyond the explicit step's stability limit: both backends
    flag the run diverged and return zeros; its neighbour in the batch is unharmed."""
    good = params.get_set("thesis_initial").to_array()
    bad = good.copy()
    bad[params.names.PARAM_INDEX["Sp"]] = 1e9
    sig = signal.random_vibration(duration=0.5, axis="z", seed=2, fade_in=0.2)
    assert ref.simulate(bad, sig).diverged[0]
    segs, div, _ = nat.simulate_rows(np.stack([bad, good]), [sig], [0, 0])
    assert div.tolist() == [True, False]
    assert not segs[0].any() and segs[1].any()


def _three_axis(duration, seeds):
    """Platform motion along x, y and z at once: three independent random vibrations."""
    parts = [signal.random_vibration(duration=duration, seed=s, fade_in=0.2) for s in seeds]
    cols = [np.stack([getattr(p, f) for p in parts], axis=1)
            for f in ("acceleration", "velocity", "displacement")]
    return signal.PlatformSignal(time=parts[0].time, acceleration=cols[0], velocity=cols[1],
                                 displacement=cols[2], dt=parts[0].dt)


def test_three_axis_motion_equals_mujoco_c(nat, ref):
    """Combined fore-aft, lateral and vertical shaking: as the reference, to AGREEMENT."""
    theta = params.get_set("thesis_grid").to_array()
    sig = _three_axis(1.0, (11, 12, 13))
    got, want = nat.simulate(theta, sig), ref.simulate(theta, sig)
    np.testing.assert_array_equal(got.platform, want.platform)
    assert np.abs(want.segments).max() > 1e3 * AGREEMENT
    np.testing.assert_allclose(got.segments, want.segments, rtol=0, atol=AGREEMENT)


def test_combined_motion_with_one_axis_equals_that_axis(nat):
    """A (T, 3) platform signal with only z non-zero gives the one-axis z run exactly."""
    one = signal.random_vibration(duration=0.5, axis="z", seed=4, fade_in=0.2)
    disp, vel = signal.translation(one)
    acc = np.zeros_like(disp)
    acc[:, 2] = one.acceleration
    three = signal.PlatformSignal(time=one.time, acceleration=acc, velocity=vel,
                                  displacement=disp, dt=one.dt)
    theta = params.get_set("thesis_grid").to_array()
    a, _, _ = nat.simulate_rows(theta[None], [one], [0])
    b, _, _ = nat.simulate_rows(theta[None], [three], [0])
    np.testing.assert_array_equal(a, b)


# ---- the code generator ------------------------------------------------------------------

def _compile(tmp_path, source: str):
    src = tmp_path / "f.c"
    src.write_text(codegen.PRELUDE + source)
    lib = tmp_path / "f.so"
    subprocess.run([native.compiler(), *native.CFLAGS, str(src), "-o", str(lib), "-lm"],
                   check=True)
    return ctypes.CDLL(str(lib))


def test_generated_c_matches_numpy(tmp_path):
    """Arithmetic, powers, comparisons, where, maximum/minimum/clip, sqrt, sin, cos, with
    Python-float constants folded: the C function equals the same code run on NumPy."""
    def body(x, y):
        xp = codegen.Expr.namespace if isinstance(x[0], codegen.Expr) else np
        a, b, c = x
        u = (a * b - 2.5) / (1.0 + c * c) + 3.0 ** 0.5
        w = xp.where(a > b, xp.sqrt(abs_(xp, c) + 1.0), -u)
        s = xp.maximum(xp.sin(a), xp.cos(y[0])) + xp.minimum(b, 0.25) + xp.clip(c, -0.1, 0.1)
        p = (b * b + 1e-3) ** 1.75 - 0.5 ** (y[1] * 0.1)
        return dict(out=(u, w, s, p, 7.0))

    def abs_(xp, v):
        return xp.abs(v)

    source = codegen.c_function("f", dict(x=(3,), y=(2,)), body, ("out",))
    lib = _compile(tmp_path, source)
    ptr = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
    lib.f.argtypes, lib.f.restype = [ptr, ptr, ptr], None
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y, out = rng.normal(size=3), rng.normal(size=2), np.zeros(5)
        lib.f(x, y, out)
        want = body(tuple(map(float, x)), tuple(map(float, y)))["out"]
        np.testing.assert_allclose(out, want, rtol=CODEGEN_RTOL, atol=0)


def test_traced_value_refuses_python_branching():
    p = codegen.Program()
    x = codegen.Expr(p, "x[0]")
    with pytest.raises(TypeError, match="where"):
        if x > 0:
            pass


@pytest.mark.parametrize("value", [0.1, -2.0, 1e-300, 3.0, 1 / 3, -0.0])
def test_literals_parse_back_exactly(value):
    text = codegen.literal(value).strip("()")
    assert float(text) == value and math.copysign(1, float(text)) == math.copysign(1, value)


def test_missing_compiler_is_a_clear_error(monkeypatch, tmp_path, config):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path / "cache"))
    with pytest.raises(native.NativeUnavailable, match="no C compiler"):
        native.NativeSimulator(config)


def test_failed_build_names_the_compiler_error(monkeypatch, tmp_path):
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path / "cache"))
    with pytest.raises(native.NativeUnavailable, match="failed"):
        native.build("this is not C;")
    assert not list((tmp_path / "cache").glob("*.so"))     # nothing half-built is cached


def test_library_is_cached_by_source(monkeypatch, tmp_path, config):
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path / "cache"))
    a = native.NativeSimulator(config).library_path
    stamp = a.stat().st_mtime_ns
    b = native.NativeSimulator(config).library_path
    assert a == b and b.stat().st_mtime_ns == stamp
    other = native.NativeSimulator(SimConfig(settle_time=1.0, shear_ratio=0.4)).library_path
    assert other != a                     # another law is another program


# ---- behind the backend protocol ---------------------------------------------------------

def test_auto_picks_native_on_a_cpu_with_a_compiler(config):
    assert backend.resolve_backend("auto") == "native"
    chosen = backend.make_backend("auto", config, workers=2)
    try:
        assert chosen.name == "native" and chosen.segments_dtype == np.float64
        assert not chosen.accelerated
        sigs = [signal.random_vibration(duration=0.5, axis=a, seed=5, fade_in=0.2) for a in "xyz"]
        theta = params.get_set("thesis_grid").to_array()
        out = chosen.simulate(np.stack([theta, theta]), sigs, np.array([2, 0]))
        ref = mujoco_c.CSimulator(config).simulate(theta, sigs[0])
        np.testing.assert_allclose(out.segments[1], ref.segments[0], rtol=0, atol=AGREEMENT)
        assert out.warnings is None
    finally:
        chosen.close()


def test_auto_falls_back_to_mujoco_when_the_build_is_impossible(monkeypatch, tmp_path, config,
                                                                  caplog):
    """No compiler: auto says so in a warning and runs MuJoCo C; an explicit native fails."""
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(native, "compiler", lambda: None)
    assert backend.resolve_backend("auto") == "mujoco"
    monkeypatch.setattr(backend, "resolve_backend", lambda name, devices=None: "native"
                        if name == "auto" else name)
    with caplog.at_level("WARNING"):
        chosen = backend.make_backend("auto", config, workers=1)
    assert chosen.name == "mujoco"
    assert "native CPU backend unavailable (no C compiler" in caplog.text
    with pytest.raises(native.NativeUnavailable, match="no C compiler"):
        backend.make_backend("native", config)
    assert "native" in names.BACKENDS

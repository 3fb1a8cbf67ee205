"""The fused backend's physics (simulate/physics/tree.py, fused.py) against MuJoCo C, in float64.

The scalar code runs eagerly on NumPy floats here (no XLA compilation: a traced step of this
model takes minutes to compile on XLA:CPU), the same code that the GPU kernel and the XLA
scans trace. The kernel's loops are checked by the opt-in heavy test at the end and, on a
GPU, by bench/fused_bench.py against MJX.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_shm.model import builder, params
from mjx_shm.simulate.engines import fused, mujoco_c, rollout
from mjx_shm.simulate.physics import contact, signal, tree


@pytest.fixture(scope="module")
def model():
    return builder.load_model()


@pytest.fixture(scope="module")
def tm(model):
    return tree.TreeModel.from_model(model)


def _random_state(m, rng, spread=0.05):
    q = m.qpos0 + spread * rng.standard_normal(m.nq)
    q[3:7] /= np.linalg.norm(q[3:7])
    return q, 0.5 * rng.standard_normal(m.nv)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tree_step_matches_mj_step(model, tm, seed):
    """One Euler step (implicit damping, springs, gravity, external forces on every body)
    equals `mj_step` to round-off: 1e-11 in qpos, 1e-9 in qvel (|qvel| ~ 1)."""
    m = model
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    damping = m.dof_damping.copy()
    m.dof_damping[:] = np.abs(rng.standard_normal(m.nv)) * 5.0
    try:
        d.qpos[:], d.qvel[:] = _random_state(m, rng)
        xfrc = 10.0 * rng.standard_normal((m.nbody, 6))
        xfrc[0] = 0.0
        d.xfrc_applied[:] = xfrc
        q0, v0 = d.qpos.copy(), d.qvel.copy()
        mujoco.mj_step(m, d)
        q, v = tuple(map(float, q0)), tuple(map(float, v0))
        kin = tree.kinematics(tm, q)
        wrenches = {b: (tree.vadd(tuple(xfrc[b, 3:]), tree.cross(kin.com[b], tuple(xfrc[b, :3]))),
                        tuple(xfrc[b, :3])) for b in tm.bodies}
        qn, vn = tree.euler_step(tm, q, v, tm.stiffness, tuple(m.dof_damping), wrenches, kin=kin)
    finally:
        m.dof_damping[:] = damping
    np.testing.assert_allclose(qn, d.qpos, rtol=0, atol=1e-11)
    np.testing.assert_allclose(vn, d.qvel, rtol=0, atol=1e-9)


def test_tree_kinematics_matches_mj_kinematics(model, tm):
    rng = np.random.default_rng(3)
    d = mujoco.MjData(model)
    d.qpos[:], _ = _random_state(model, rng, spread=0.3)
    mujoco.mj_kinematics(model, d)
    kin = tree.kinematics(tm, tuple(map(float, d.qpos)))
    for b in tm.bodies:
        np.testing.assert_allclose(kin.xpos[b], d.xpos[b], atol=1e-13)
        np.testing.assert_allclose(kin.xmat[b], d.xmat[b].reshape(3, 3), atol=1e-13)
        np.testing.assert_allclose(kin.com[b], d.xipos[b], atol=1e-13)


def test_tree_refuses_what_it_does_not_implement():
    xml = """<mujoco><worldbody><body><joint type="hinge" range="-1 1" limited="true"/>
             <geom size="0.1" mass="1"/></body></worldbody><actuator/></mujoco>"""
    with pytest.raises(ValueError, match="joint limits"):
        tree.TreeModel.from_model(mujoco.MjModel.from_xml_string(xml))


@pytest.fixture(scope="module")
def sim():
    return fused.FusedSimulator(rollout.SimConfig(), kernel="xla")


def test_fused_contact_matches_contact_forces(model, sim):
    """The scalar contact wrenches equal `contact.contact_forces` (the MJX/MuJoCo C law),
    with every pair penetrating and sliding (pelvis lowered 3 cm, random velocities)."""
    rng = np.random.default_rng(4)
    m = sim.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = _random_state(m, rng, spread=0.01)
    d.qpos[2] -= 0.03
    mujoco.mj_forward(m, d)
    theta = params.get_set("thesis_initial").to_array()
    k, c = (np.asarray(x) for x in params.contact_coefficients(theta, sim.fixed))
    px, pv = np.array([0.012, -0.002, 0.003]), np.array([0.05, 0.02, -0.03])
    z = rng.normal(scale=1e-4, size=(sim.geom.n_pairs, 3))
    ref = contact.contact_forces(sim.geom, d.xpos, d.xmat.reshape(-1, 3, 3), d.cvel,
                                 d.subtree_com[m.body_rootid], px, pv, k, c, z,
                                 sim.config.contact_law, sim.config.timestep)
    assert np.all(ref["penetration"] > 0)
    xfrc = contact.to_xfrc(sim.geom, ref["force"], ref["point"], d.xipos)
    kin = tree.kinematics(sim.tree, tuple(map(float, d.qpos)))
    vel, _ = tree.velocities(sim.tree, kin, tuple(map(float, d.qvel)))
    got, z_next = sim.contact_wrenches(kin, vel, tuple(k), tuple(c), tuple(px), tuple(pv),
                                       tuple(tuple(map(float, zp)) for zp in z))
    assert set(got) == set(int(b) for b in sim.geom.body_id)
    for b, (torque, force) in got.items():
        f, t = xfrc[b, :3], xfrc[b, 3:]
        np.testing.assert_allclose(force, f, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(torque, t + np.cross(d.xipos[b], f), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(np.array(z_next, float), ref["bristle"], rtol=1e-12, atol=1e-15)


def test_fused_steps_follow_mujoco_c_with_contacts(sim):
    """150 steps of the fused step, seat shaking vertically, from the unsettled posture (the
    body drops onto the seat: contacts engage mid-run), against `mujoco_c.CSimulator.step`:
    positions within 1e-9 m/rad."""
    csim = mujoco_c.CSimulator(sim.config)
    theta = params.get_set("thesis_initial").to_array()
    m = csim._model_for(theta)
    d = mujoco.MjData(m)
    k, c = (np.asarray(x) for x in params.contact_coefficients(theta, sim.fixed))
    stiff, damp = sim.joint_params(tuple(map(float, theta)))
    sig = signal.random_vibration(duration=0.2, axis="z", fade_in=0.05, seed=1)
    axis = np.array([0.0, 0.0, 1.0])
    q, v = m.qpos0.copy(), np.zeros(m.nv)
    z_c = z_f = np.zeros((sim.geom.n_pairs, 3))
    touched = False
    for i in range(150):
        px, pv = sig.displacement[i] * axis, sig.velocity[i] * axis
        touched |= bool(np.any(csim.contact_state(m, d, z_c, k, c, px, pv)["normal_force"] > 0))
        z_c = csim.step(m, d, z_c, k, c, px, pv)
        q, v, z_f, _ = sim._fused_step(q, v, z_f, stiff, damp, tuple(k), tuple(c), px, pv)
    assert touched and np.any(z_c != 0)
    np.testing.assert_allclose(z_f, z_c, rtol=0, atol=1e-11)
    np.testing.assert_allclose(q, d.qpos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v, d.qvel, rtol=0, atol=1e-7)


def test_fused_backend_is_selectable():
    from mjx_shm.simulate import backend

    assert backend.resolve_backend("fused") == "fused"
    with pytest.raises(ValueError, match="fused"):
        backend.resolve_backend("fast")
    with pytest.raises(ValueError, match="kernel"):
        fused.FusedSimulator(rollout.SimConfig(), kernel="cuda")


# Opt-in (pytest -m heavy): the kernel in Pallas's interpreter and the XLA scans each take
# minutes to compile on a 2-core CPU.
@pytest.mark.heavy
def test_kernel_interpreted_matches_mjx():
    cfg = rollout.SimConfig(chunk_size=4, settle_time=0.2)      # float64: tests/conftest.py
    th = np.stack([params.get_set("thesis_initial").to_array()] * 3)
    th[1] *= 1.1
    th[2] *= 0.9
    sigs = [signal.random_vibration(duration=0.3, axis=a, fade_in=0.1, seed=i)
            for i, a in enumerate("xyz")]
    which = np.array([2, 0, 1])
    ref = rollout.Simulator(cfg)
    st, ts = ref.settle(th)
    segs, div = ref.excite_rows(th, st, sigs, which)
    # the accurate sin/cos/pow: this checks the kernel's loops against MJX to round-off
    ker = fused.FusedSimulator(cfg, kernel="interpret", block=4, fast_math=False)
    st2, ts2 = ker.settle(th)
    segs2, div2 = ker.excite_rows(th, st2, sigs, which)
    np.testing.assert_allclose(ts2, ts)
    np.testing.assert_array_equal(div2, div)
    np.testing.assert_allclose(np.asarray(st2["qpos"]), np.asarray(st.data.qpos), atol=1e-10)
    np.testing.assert_allclose(np.asarray(st2["bristle"]), np.asarray(st.bristle), atol=1e-12)
    np.testing.assert_allclose(segs2, segs, atol=1e-10)


def test_fast_math_forms():
    """`tree.sincos(fast=True)` within 1e-8 of sin/cos for any angle, `tree.power(fast=True)`
    equal to x**e to float64 round-off."""
    x = np.linspace(-20.0, 20.0, 4001)
    s, c = tree.sincos(x, fast=True)
    np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=1e-8)
    np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=1e-8)
    base = np.logspace(-18, 2, 200)
    for e in (2.0 / 3.0, 4.0 / 3.0, 0.75, 1.0):
        np.testing.assert_allclose(tree.power(base, e, fast=True), base**e, rtol=1e-13)


def test_fast_math_step_close_to_mj_step(model):
    """With fast_math the step stays within 1e-6 of `mj_step` (joint angles up to ~1 rad)."""
    tm_fast = tree.TreeModel.from_model(model, fast_math=True)
    rng = np.random.default_rng(5)
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = _random_state(model, rng, spread=0.5)
    q0, v0 = d.qpos.copy(), d.qvel.copy()
    mujoco.mj_step(model, d)
    qn, vn = tree.euler_step(tm_fast, tuple(map(float, q0)), tuple(map(float, v0)),
                             tm_fast.stiffness, tuple(model.dof_damping), {})
    np.testing.assert_allclose(qn, d.qpos, rtol=0, atol=1e-8)
    np.testing.assert_allclose(vn, d.qvel, rtol=0, atol=1e-5)
    assert np.abs(np.asarray(vn) - d.qvel).max() > 0   # the short forms really ran


@pytest.mark.parametrize("fast_math", [False, True])
def test_kernel_lowers_to_triton(fast_math):
    """Both kernels lower to Triton IR for CUDA on a CPU-only machine: every operation of the
    step has a Pallas-Triton lowering (e.g. `jnp.round` has none; `tree.sincos` uses floor).
    Each kernel has one packed input load and one packed store: Triton's coalescing pass costs
    ~(tensor loads + stores) x (kernel size)^2, and one access per state entry made the
    compilation take minutes (bench/FINDINGS.md, "Why the fused kernels read and write packed
    rows")."""
    import re

    import jax.numpy as jnp

    sim = fused.FusedSimulator(rollout.SimConfig(chunk_size=32, settle_time=0.1),
                               kernel="pallas", fast_math=fast_math)
    th = jnp.asarray(np.stack([params.get_set("thesis_initial").to_array()] * 32), jnp.float32)
    texts = sim._runner.triton_texts(th, excite_steps=200)
    assert sorted(texts) == ["excite", "settle"]
    for text in texts.values():
        assert "tt.func" in text
        # the input, and the read that Pallas's `ref[...] = x` (a swap) emits before a store
        assert len(re.findall(r"tt\.load .*tensor<", text)) == 2
        assert len(re.findall(r"tt\.store .*tensor<", text)) == 1


def test_pack_unpack_columns():
    """The kernels' packed rows: `_pack` (pairwise joins) puts column j at j, `_unpack`
    (power-of-two splits) reads them back; width 1 and a zero-padded tail included."""
    import jax.numpy as jnp

    from mjx_shm.simulate.engines import kernel

    rng = np.random.default_rng(0)
    for n_cols, width in ((1, 1), (5, 8), (27, 32), (120, 128)):
        cols = tuple(jnp.asarray(rng.standard_normal(4)) for _ in range(n_cols))
        packed = np.asarray(kernel._pack(cols, width))
        want = np.zeros((4, width))
        want[:, :n_cols] = np.stack(cols, axis=1)
        np.testing.assert_array_equal(packed, want)
        back = kernel._unpack(packed)
        assert len(back) == width
        np.testing.assert_array_equal(np.stack(back, axis=1), want)


def test_packed_input_columns():
    """`KernelRunner._packed` puts each field at the column the kernels read it from
    (kernel.TH, Q, Z, POSE, AMP) and refuses more signals than the 128 columns hold."""
    import jax.numpy as jnp

    from mjx_shm.simulate.engines import kernel

    sim = fused.FusedSimulator(rollout.SimConfig(chunk_size=32), kernel="pallas")
    runner = sim._runner
    th = jnp.asarray(np.stack([params.get_set("thesis_initial").to_array()] * 4))
    rng = np.random.default_rng(1)
    qpos, z, pose, amp = (jnp.asarray(rng.standard_normal((4, w))) for w in (27, 21, 36, 12))
    x = np.asarray(runner._packed(th, qpos, z, (pose, amp)))
    assert x.shape == (4, kernel.IN_WIDTH)
    for start, field in ((kernel.TH, th), (kernel.Q, qpos), (kernel.Z, z),
                         (kernel.POSE, pose), (kernel.AMP, amp)):
        np.testing.assert_array_equal(x[:, start:start + field.shape[1]], field)
    assert kernel.AMP + 12 == kernel.IN_WIDTH                  # up to 12 signals
    with pytest.raises(ValueError, match="overruns column 128"):
        runner._packed(th, qpos, z, (pose, jnp.zeros((4, 13))))     # 13 signals
    # the kernel's scalar contact coefficients equal params.contact_coefficients
    k, c = params.contact_coefficients(th[0])
    ks, cs = sim.contact_coefficients(tuple(th[0]))
    np.testing.assert_array_equal(np.array(ks, float), np.asarray(k))
    np.testing.assert_array_equal(np.array(cs, float), np.asarray(c))


def test_kernel_reads_each_rows_signal_along_three_axes():
    """The kernel's platform input (`fused.kernel_signals` rows, `kernel.platform_value` with
    one weight per signal) gives each row its own signal's x, y, z: for one-axis signals the
    same values as `signal.translation` (x e), for a combined (T, 3) signal its columns,
    whatever the other signals hold. Eager NumPy: the kernel's own arithmetic, no compile."""
    from mjx_shm.simulate.engines import kernel

    one = signal.random_vibration(duration=0.2, fade_in=0.05, seed=2)
    rng = np.random.default_rng(5)
    three = rng.standard_normal((one.n_samples, 3))
    combined = signal.PlatformSignal(time=one.time, acceleration=three, velocity=2 * three,
                                     displacement=three, dt=one.dt)
    sigs = [one.with_axis("y"), combined, one.with_axis("z")]
    disp, vel = rollout.stacked_translation(sigs)                        # (S, T, 3)
    rows = fused.kernel_signals(disp, 4)
    assert rows.shape == (12, one.n_samples) and not rows[9:].any()
    for j, sig in enumerate(sigs):
        want, _ = signal.translation(sig)
        amp = [float(s == j) for s in range(4)]
        for i in (0, 57, one.n_samples - 1):
            got = kernel.platform_value(amp, rows, i, 4)
            np.testing.assert_array_equal(np.array(got), want[i])


def test_auto_picks_fused_on_one_gpu(monkeypatch):
    from mjx_shm.simulate import backend

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(jax, "local_device_count", lambda: 1)
    assert backend.resolve_backend("auto") == "fused"
    monkeypatch.setattr(jax, "local_device_count", lambda: 4)
    assert backend.resolve_backend("auto") == "mjx"          # the kernel runs on one device
    assert backend.resolve_backend("auto", devices=1) == "fused"
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert backend.resolve_backend("auto") in ("native", "mujoco")    # tests/test_native.py


class _FailingKernel:
    def __init__(self, config):
        pass

    def precompile(self, signals):
        pass

    def settle(self, thetas):
        raise RuntimeError("triton: cannot compile")


class _FakeMJX:
    """Stands in for the MJX rollout (its CPU compilation takes a minute): known outputs."""

    def __init__(self, config):
        self.config = config

    def settle(self, thetas):
        return np.zeros((len(thetas), 3)), np.full(len(thetas), 0.5)

    def excite_rows(self, thetas, settled, signals, which):
        n_rec = signals[0].n_samples // self.config.substeps
        return np.full((len(thetas), n_rec, 3, 6), 7.0), np.zeros(len(thetas), bool)


@pytest.mark.parametrize("backend", ["auto", "fused"])
def test_failing_kernel_falls_back_to_mjx_only_under_auto(monkeypatch, backend):
    from mjx_shm.simulate import settings, simulation

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(jax, "local_device_count", lambda: 1)
    monkeypatch.setattr(fused, "FusedSimulator", _FailingKernel)
    monkeypatch.setattr(rollout, "Simulator", _FakeMJX)
    sim = simulation.Simulation(settings.SimSettings(backend=backend, duration=1.0))
    assert sim.backend == "fused"
    thetas = np.ones((2, 32))
    if backend == "fused":                   # chosen explicitly: the error is the user's to see
        with pytest.raises(RuntimeError, match="triton"):
            sim.run("vertical", thetas)
        return
    r = sim.run("vertical", thetas)
    assert sim.backend == "mjx"
    np.testing.assert_array_equal(r.segments, 7.0)
    np.testing.assert_array_equal(r.settle_time, 0.5)


class _RecordingRunner:
    """Stands in for the GPU kernels: settles to qpos0, records zeros; counts row shapes."""

    def __init__(self, sim):
        self.sim, self.shapes = sim, []

    def settle(self, thetas):
        self.shapes.append(thetas.shape[0])
        n = thetas.shape[0]
        return (jnp.tile(jnp.asarray(self.sim.mj_model.qpos0), (n, 1)),
                jnp.zeros((n, self.sim.geom.n_pairs, 3)), jnp.full(n, 0.25))

    def excite(self, thetas, qpos, bristle, pose, amp, disp, vel):
        self.shapes.append(thetas.shape[0])
        n_rec = 5
        return jnp.zeros((n_rec, thetas.shape[0], 3, 6)), jnp.zeros(thetas.shape[0], bool)


def test_kernel_path_compiles_one_shape_per_chunk():
    """Grids of different sizes reuse one compiled settled-pose program (each new size cost
    ~2.7 s of compilation per round on an H100 before) and hand the kernels full chunks."""
    sim = fused.FusedSimulator(rollout.SimConfig(chunk_size=32, settle_time=0.01),
                               kernel="interpret")
    sim._runner = _RecordingRunner(sim)
    sig = signal.random_vibration(duration=0.5, axis="z", fade_in=0.1)
    theta = params.get_set("thesis_grid").to_array()
    for n in (3, 7, 40):
        settled, t = sim.settle(np.tile(theta, (n, 1)))
        assert settled["qpos"].shape[0] == n and t.shape == (n,)
        sim.excite_rows(np.tile(theta, (n, 1)), settled, [sig], np.zeros(n, int))
    assert sim._settled_jit.jitted._cache_size() == 1
    assert set(sim._runner.shapes) == {32}
    # the settled pose of a row at qpos0 is MuJoCo's own kinematics at qpos0
    m = sim.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    body = int(sim.response_bodies[0])
    np.testing.assert_allclose(settled["xpos"][0, 0], d.xpos[body], atol=1e-6)


def test_ahead_of_time_runs_the_announced_shapes_and_falls_back_otherwise():
    from mjx_shm.simulate.engines import kernel

    aot = kernel.AheadOfTime(lambda x, y, n: (x * n + y.sum(), y), static_argnames=("n",))
    spec = jax.ShapeDtypeStruct
    aot.start(spec((4,), jnp.float32), spec((2, 3), jnp.float32), n=3)
    x, y = jnp.arange(4.0, dtype=jnp.float32), jnp.ones((2, 3), jnp.float32)
    out, _ = aot(x, y, n=3)
    np.testing.assert_allclose(out, np.arange(4.0) * 3 + 6)
    assert aot.hits == 1 and aot.jitted._cache_size() == 0      # the background executable
    out, _ = aot(x, y, n=2)                                        # not announced: the jit
    np.testing.assert_allclose(out, np.arange(4.0) * 2 + 6)
    aot(jnp.arange(5.0, dtype=jnp.float32), y, n=3)
    assert aot.hits == 1 and aot.jitted._cache_size() == 2


def test_precompiled_kernels_are_the_ones_the_batches_run():
    """`FusedSimulator.precompile` must announce exactly the shapes and dtypes that settling
    and excitation then pass (else the background compilations are wasted): cheap stand-ins
    for the two kernels, the real call path around them."""
    from mjx_shm.simulate.engines import kernel

    sim = fused.FusedSimulator(rollout.SimConfig(chunk_size=32, settle_time=0.01),
                               kernel="interpret")
    nq, qpos0 = sim.tree.nq, jnp.asarray(sim.mj_model.qpos0)
    run = sim._runner

    def settle(thetas):
        n = thetas.shape[0]
        return (jnp.tile(qpos0.astype(thetas.dtype), (n, 1)),
                jnp.zeros((n, kernel.N_Z // 3, 3), thetas.dtype), thetas[:, 0] * 0)

    def excite(thetas, qpos, bristle, pose, amp, disp, vel, n_signals):
        n_rec = disp.shape[-1] // sim.config.substeps
        return jnp.zeros((thetas.shape[0], n_rec, 3, 6), thetas.dtype) + pose.sum(), \
            thetas[:, 0] > 1e12

    run._settle = kernel.AheadOfTime(settle)
    run._excite = kernel.AheadOfTime(excite, static_argnames=("n_signals",))
    sigs = [signal.random_vibration(duration=0.3, axis=a, fade_in=0.1) for a in "xyz"]
    sim.precompile(sigs)
    theta = params.get_set("thesis_grid").to_array()
    th = np.tile(theta, (5, 1))
    settled, _ = sim.settle(th)
    segs, div = sim.excite_rows(th, settled, sigs, np.arange(5) % 3)
    assert segs.shape == (5, 30, 3, 6) and not div.any()
    for aot in (run._settle, run._excite, sim._settled_jit):
        assert aot.hits == 1 and aot.jitted._cache_size() == 0


def test_fast_math_switch(monkeypatch):
    """$MJX_SHM_FAST_MATH picks the kernel's default; a misspelt value names the variable."""
    monkeypatch.delenv(fused.FAST_MATH_ENV, raising=False)
    assert fused.default_fast_math() is fused.FAST_MATH_DEFAULT
    for value, expected in (("1", True), ("ON", True), ("false", False), ("0", False)):
        monkeypatch.setenv(fused.FAST_MATH_ENV, value)
        assert fused.default_fast_math() is expected
    monkeypatch.setenv(fused.FAST_MATH_ENV, "maybe")
    with pytest.raises(ValueError, match="MJX_SHM_FAST_MATH='maybe'"):
        fused.default_fast_math()
    monkeypatch.setenv(fused.FAST_MATH_ENV, "1")
    assert fused.FusedSimulator(rollout.SimConfig(), kernel="xla").tree.fast_math is True
    assert fused.FusedSimulator(rollout.SimConfig(), kernel="xla",
                                fast_math=False).tree.fast_math is False


class _SignalRecordingRunner:
    """Stands in for the kernel: each row's first response channel is the x motion of the
    signal its weights select, sample by sample (what the kernel's `platform_value` reads)."""

    def __init__(self, substeps):
        self.substeps, self.calls = substeps, []

    def excite(self, thetas, qpos, bristle, pose, amp, disp, vel):
        amp, disp = np.asarray(amp), np.asarray(disp)
        self.calls.append(amp.shape[1])
        assert amp.shape[1] <= fused.MAX_KERNEL_SIGNALS
        x = amp @ disp[0::3]                                        # (rows, T) the row's x
        n = disp.shape[1] // self.substeps
        segs = np.zeros((amp.shape[0], n, 3, 6))
        segs[:, :, 0, 0] = x[:, self.substeps - 1::self.substeps][:, :n]
        return segs, np.zeros(amp.shape[0], bool)


def test_more_signals_than_one_kernel_call_reads_run_in_groups():
    """30 rows, each with a signal of its own (an identify analysis's draws): the kernel is
    called with at most MAX_KERNEL_SIGNALS signals at a time and every row gets its own."""
    from mjx_shm.simulate.engines import kernel as kernel_lib

    assert fused.MAX_KERNEL_SIGNALS == kernel_lib.IN_WIDTH - kernel_lib.AMP
    cfg = rollout.SimConfig(chunk_size=8, settle_time=0.1)
    sim = fused.FusedSimulator(cfg, kernel="interpret", block=4)
    runner = _SignalRecordingRunner(cfg.substeps)
    sim._runner = runner                        # the kernel itself: the heavy tests above
    n = 30
    sigs = [signal.random_vibration(duration=0.2, axis="xyz"[k % 3], seed=100 + k, fade_in=0.05)
            for k in range(n)]
    which = np.random.default_rng(0).permutation(n)
    thetas = np.repeat(params.get_set("thesis_grid").to_array()[None], n, 0)
    nq, pairs = sim.tree.nq, sim.geom.n_pairs
    settled = {"qpos": np.zeros((n, nq)), "bristle": np.zeros((n, pairs, 3)),
               "xpos": np.zeros((n, 4, 3)), "xmat": np.zeros((n, 4, 9))}
    segs, div = sim.excite_rows(thetas, settled, sigs, which)
    assert len(runner.calls) > 1 and max(runner.calls) <= fused.MAX_KERNEL_SIGNALS
    for r in range(n):
        disp, _ = rollout.stacked_translation([sigs[which[r]]])
        want = disp[0, cfg.substeps - 1::cfg.substeps, 0][:segs.shape[1]]
        np.testing.assert_array_equal(segs[r, :, 0, 0], want)
    assert not div.any()

"""The fused backend's physics (simulate/physics/tree.py, fused.py) against MuJoCo C, in float64.

The scalar code runs eagerly on NumPy floats here (no XLA compilation: a traced step of this
model takes minutes to compile on XLA:CPU), the same code that the GPU kernel and the XLA
scans trace. The kernel's loops are checked by the opt-in heavy test (per-row signals,
against MJX to 1e-10) and, on a GPU, by bench/fused_bench.py against MJX; how the excitation
kernel reads each row's own signal, by a short run in Pallas's interpreter with a stand-in
step (exact against MJX's reading).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_shm.model import builder, names, params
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
    """Four rows, each with a signal of its own out of five (more than the three motions':
    the kernel's input of any count of signals, read per row)."""
    cfg = rollout.SimConfig(chunk_size=4, settle_time=0.2)      # float64: tests/conftest.py
    th = np.stack([params.get_set("thesis_initial").to_array()] * 4)
    th[1] *= 1.1
    th[2] *= 0.9
    th[3] *= 1.05
    sigs = [signal.random_vibration(duration=0.3, axis=a, fade_in=0.1, seed=i)
            for i, a in enumerate("xyzxz")]
    which = np.array([4, 0, 1, 3])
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


def _platform_step(sim, q, v, z, stiff, damp, k, c, px, pv):
    """Stands in for `kernel._step`: the state stays, the "kinematics" are the platform's
    displacement and velocity handed to the step."""
    return q, v, z, (px, pv)


def _platform_response(sim, kin, ref):
    """Stands in for `kernel._response`: body 0's offset is the platform displacement, body
    1's its velocity, body 2's zero; every rotation the identity; the pelvis at rest."""
    px, pv = kin
    rot = (1.0, 0.0, 0.0, 0.0, 1.0)                  # r00, r10, r20, r21, r22 of the identity
    zero = tuple(0.0 * x for x in px)
    one = tuple(r + 0.0 * px[0] for r in rot)
    return tuple(px) + one + tuple(pv) + one + zero + one, zero


def test_excite_kernel_gives_each_row_its_own_signal(monkeypatch):
    """The excitation kernel itself (`kernel._excite_kernel`: the packed input with the
    signal index column, the per-step gather, chunks and padded rows), run by Pallas's
    interpreter with the physics step replaced by a stand-in that records the platform
    motion it is handed: 10 rows following 7 signals (64 slots) read, at every recorded
    step, exactly the displacement and velocity that MJX's rollout reads for them
    (`rollout.platform_reader` of `stacked_translation`). The physics with per-row signals
    is the heavy test's above (minutes of compilation on a CPU)."""
    from mjx_shm.simulate.engines import kernel

    monkeypatch.setattr(kernel, "_step", _platform_step)
    monkeypatch.setattr(kernel, "_response", _platform_response)
    cfg = rollout.SimConfig(chunk_size=8, settle_time=0.05, sample_rate=250.0)
    sim = fused.FusedSimulator(cfg, kernel="interpret", block=4)
    sigs = [signal.random_vibration(duration=0.1, axis="xyz"[k % 3], seed=k, fade_in=0.02)
            for k in range(7)]
    which = np.array([6, 0, 3, 3, 1, 5, 2, 4, 6, 0])
    n, bodies = len(which), len(sim.response_bodies)
    thetas = np.repeat(params.get_set("thesis_grid").to_array()[None], n, 0)
    settled = {"qpos": np.zeros((n, sim.tree.nq)), "bristle": np.zeros((n, sim.geom.n_pairs, 3)),
               "xpos": np.zeros((n, bodies, 3)), "xmat": np.tile(np.eye(3), (n, bodies, 1, 1))}
    segs, div = sim.excite_rows(thetas, settled, sigs, which)
    disp, vel = (jnp.asarray(x) for x in rollout.stacked_translation(
        sigs, rollout.signal_slots(len(sigs))))
    read = rollout.platform_reader(jnp.asarray(which))              # MJX's reading, per row
    steps = np.arange(segs.shape[1]) * cfg.substeps + cfg.substeps - 1
    want_d = np.stack([np.asarray(read(disp, i)) for i in steps], axis=1)   # (rows, T, 3)
    want_v = np.stack([np.asarray(read(vel, i)) for i in steps], axis=1)
    assert segs.shape == (n, 25, bodies, 6) and not div.any()
    np.testing.assert_array_equal(segs[:, :, 0, :3], want_d)
    np.testing.assert_array_equal(segs[:, :, 1, :3], want_v)
    assert np.abs(want_d).max() > 0 and np.abs(want_v).max() > 0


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
    Each kernel has one packed input load and one packed store, and the excitation one gather
    of its rows' platform motion per step: Triton's coalescing pass costs ~(tensor loads +
    stores) x (kernel size)^2, and one access per state entry made the compilation take
    minutes (bench/FINDINGS.md, "Why the fused kernels read and write packed rows")."""
    import re

    import jax.numpy as jnp

    sim = fused.FusedSimulator(rollout.SimConfig(chunk_size=32, settle_time=0.1),
                               kernel="pallas", fast_math=fast_math)
    th = jnp.asarray(np.stack([params.get_set("thesis_initial").to_array()] * 32), jnp.float32)
    texts = sim._runner.triton_texts(th, excite_steps=200)
    assert sorted(texts) == ["excite", "settle"]
    for name, text in texts.items():
        assert "tt.func" in text
        # the input, the read that Pallas's `ref[...] = x` (a swap) emits before a store, and
        # in the excitation the platform gather: (32 rows, 8) values of the rows' signals
        gathers = re.findall(r"tt\.load .*tensor<32x8x!tt\.ptr", text)
        assert len(gathers) == (1 if name == "excite" else 0)
        assert len(re.findall(r"tt\.load .*tensor<", text)) == 2 + len(gathers)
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
    (kernel.TH, Q, Z, POSE, SIG) and refuses a field that overruns the next one's columns."""
    import jax.numpy as jnp

    from mjx_shm.simulate.engines import kernel

    sim = fused.FusedSimulator(rollout.SimConfig(chunk_size=32), kernel="pallas")
    runner = sim._runner
    th = jnp.asarray(np.stack([params.get_set("thesis_initial").to_array()] * 4))
    rng = np.random.default_rng(1)
    qpos, z, pose = (jnp.asarray(rng.standard_normal((4, w))) for w in (27, 21, 36))
    sig = jnp.asarray([[0.0], [5.0], [2.0], [130.0]])
    x = np.asarray(runner._packed(th, qpos, z, (pose, sig)))
    assert x.shape == (4, kernel.IN_WIDTH)
    for start, field in ((kernel.TH, th), (kernel.Q, qpos), (kernel.Z, z),
                         (kernel.POSE, pose), (kernel.SIG, sig)):
        np.testing.assert_array_equal(x[:, start:start + field.shape[1]], field)
    assert kernel.POSE + runner.pose_width == kernel.SIG     # the pose fills its columns
    with pytest.raises(ValueError, match="overruns column 80"):
        runner._packed(th, qpos, jnp.zeros((4, 22)), (pose, sig))   # 22 deflections
    # the kernel's scalar contact coefficients equal params.contact_coefficients
    k, c = params.contact_coefficients(th[0])
    ks, cs = sim.contact_coefficients(tuple(th[0]))
    np.testing.assert_array_equal(np.array(ks, float), np.asarray(k))
    np.testing.assert_array_equal(np.array(cs, float), np.asarray(c))


def test_kernel_reads_each_rows_signal_along_three_axes():
    """The kernel's platform input (`kernel.kernel_signals`, read by `kernel.platform_value`
    with each row's signal index) gives each row its own signal's displacement and velocity
    along x, y, z: for one-axis signals the values of `signal.translation` (x e), for a
    combined (T, 3) signal its columns, whatever the neighbouring rows follow; 70 signals,
    more than one bucket of slots. Eager NumPy: the kernel's own indexing, no compile."""
    from mjx_shm.simulate.engines import kernel

    one = signal.random_vibration(duration=0.2, fade_in=0.05, seed=2)
    rng = np.random.default_rng(5)
    three = rng.standard_normal((one.n_samples, 3))
    combined = signal.PlatformSignal(time=one.time, acceleration=three, velocity=2 * three,
                                     displacement=three, dt=one.dt)
    sigs = [one.with_axis("y"), combined, one.with_axis("z")]
    sigs += [signal.random_vibration(duration=0.2, fade_in=0.05, seed=10 + j,
                                     axis="xyz"[j % 3]) for j in range(67)]
    plat = kernel.kernel_signals(sigs)
    assert plat.shape == (one.n_samples, rollout.signal_slots(70), kernel.PLATFORM_WIDTH)
    assert rollout.signal_slots(70) == 128 and not plat[:, 70:].any()
    which = rng.permutation(70)                          # row r follows signal which[r]
    for i in (0, 57, one.n_samples - 1):
        disp, vel = kernel.platform_value(which, plat, i)
        for r, j in enumerate(which):
            want_d, want_v = signal.translation(sigs[j])
            np.testing.assert_array_equal([float(x[r]) for x in disp], want_d[i])
            np.testing.assert_array_equal([float(x[r]) for x in vel], want_v[i])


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
        # small known excursions: a plausible run (`divergence.judge` blanks a 7 m one)
        return np.full((len(thetas), n_rec, 3, 6), 7e-3), np.zeros(len(thetas), bool)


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
    np.testing.assert_array_equal(r.segments, 7e-3)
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

    def platform(self, signals, dtype):
        return None

    def excite(self, thetas, qpos, bristle, pose, which, plat):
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

    def excite(thetas, qpos, bristle, pose, sig, plat):
        n_rec = plat.shape[0] // sim.config.substeps
        return jnp.zeros((thetas.shape[0], n_rec, 3, 6), thetas.dtype) + pose.sum(), \
            thetas[:, 0] > 1e12

    run._settle = kernel.AheadOfTime(settle)
    run._excite = kernel.AheadOfTime(excite)
    sigs = [signal.random_vibration(duration=0.3, axis=a, fade_in=0.1) for a in "xyz"]
    sim.precompile(sigs)
    theta = params.get_set("thesis_grid").to_array()
    th = np.tile(theta, (5, 1))
    settled, _ = sim.settle(th)
    segs, div = sim.excite_rows(th, settled, sigs, np.arange(5) % 3)
    assert segs.shape == (5, 30, 3, 6) and not div.any()
    for aot in (run._settle, run._excite, sim._settled_jit):
        assert aot.hits == 1 and aot.jitted._cache_size() == 0
    # another count of signals in the same bucket of slots runs the same executable
    more = sigs + [signal.random_vibration(duration=0.3, axis="z", fade_in=0.1, seed=9)] * 40
    sim.precompile(more)
    sim.excite_rows(th, settled, more, np.array([0, 42, 7, 2, 20]))
    sim.excite_rows(th, settled, more[:30], np.array([0, 29, 7, 2, 20]))
    assert run._excite.hits == 3 and run._excite.jitted._cache_size() == 0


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
    """Stands in for the kernel's loops: each row's first response channel is the x motion of
    its signal in the kernel's platform input (row `which[r]` of `kernel.kernel_signals`)."""

    def __init__(self, runner, substeps):
        self.runner, self.substeps, self.calls = runner, substeps, []

    def platform(self, signals, dtype):
        return self.runner.platform(signals, dtype)

    def precompile(self, *args):
        pass

    def settle(self, thetas):
        return _RecordingRunner(self.runner.sim).settle(thetas)

    def excite(self, thetas, qpos, bristle, pose, which, plat):
        self.calls.append((len(which), plat.shape))
        n = plat.shape[0] // self.substeps
        steps = np.arange(n) * self.substeps + self.substeps - 1     # each sample's last step
        segs = np.zeros((len(which), n, 3, 6))
        segs[:, :, 0, 0] = np.asarray(plat)[steps][:, np.asarray(which), 0].T
        return segs, np.zeros(len(which), bool)


def test_any_number_of_signals_run_in_one_kernel_call_per_chunk():
    """30 rows, each with a signal of its own (an identify analysis's draws): one kernel call
    per chunk of rows, every signal in its input, and every row gets its own signal."""
    cfg = rollout.SimConfig(chunk_size=8, settle_time=0.1)
    sim = fused.FusedSimulator(cfg, kernel="interpret", block=4)
    runner = _SignalRecordingRunner(sim._runner, cfg.substeps)
    sim._runner = runner                        # the kernel's loops: the heavy test below
    n = 30
    sigs = [signal.random_vibration(duration=0.2, axis="xyz"[k % 3], seed=100 + k, fade_in=0.05)
            for k in range(n)]
    which = np.random.default_rng(0).permutation(n)
    thetas = np.repeat(params.get_set("thesis_grid").to_array()[None], n, 0)
    nq, pairs = sim.tree.nq, sim.geom.n_pairs
    settled = {"qpos": np.zeros((n, nq)), "bristle": np.zeros((n, pairs, 3)),
               "xpos": np.zeros((n, 4, 3)), "xmat": np.zeros((n, 4, 9))}
    segs, div = sim.excite_rows(thetas, settled, sigs, which)
    assert [c[0] for c in runner.calls] == [8, 8, 8, 8]          # 4 chunks of 8 rows
    assert {c[1] for c in runner.calls} == {(sigs[0].n_samples, 64, 8)}
    for r in range(n):
        disp, _ = rollout.stacked_translation([sigs[which[r]]])
        want = disp[0, cfg.substeps - 1::cfg.substeps, 0][:segs.shape[1]]
        np.testing.assert_array_equal(segs[r, :, 0, 0], want)
    assert not div.any()


class _NoMJX:
    def __init__(self, config):
        raise AssertionError("the fused backend fell back to MJX")


def test_seeded_requests_run_on_the_fused_backend_without_falling_back(monkeypatch, caplog):
    """`backend: auto` on one GPU: a batch of 30 signals (the three motions' and 27 of
    requests with their own seeds, an identify analysis's draws) runs on the fused backend,
    each row with its own signal; MJX is never made (the issue's failure fell back to it)."""
    from mjx_shm.simulate import settings, simulation

    class StandIn(fused.FusedSimulator):
        def __init__(self, config):
            super().__init__(config, kernel="interpret", block=4)
            self._runner = _SignalRecordingRunner(self._runner, config.substeps)

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(jax, "local_device_count", lambda: 1)
    monkeypatch.setattr(fused, "FusedSimulator", StandIn)
    monkeypatch.setattr(rollout, "Simulator", _NoMJX)
    sim = simulation.Simulation(settings.SimSettings(backend="auto", duration=1.2,
                                                     sample_rate=50.0, settle_time=0.01,
                                                     chunk_size=8))
    theta = params.get_set("thesis_grid").to_array()[None]
    asked = [(m, theta, s) for s in (None, *range(100, 190, 10)) for m in names.MOTIONS]
    with caplog.at_level("WARNING"):
        got = sim.run_many(asked)
    assert sim.backend == "fused" and "falls back" not in caplog.text
    assert {c[1][1] for c in sim._backend.current.simulator._runner.calls} == {64}
    for (m, _, seed), resp in zip(asked, got):
        _, plat = sim.record(m, seed)                         # the row's own platform record
        axis = names.MOTION_AXIS[m]
        np.testing.assert_array_equal(resp.segments[0, :, 0, 0],
                                      plat if axis == 0 else np.zeros_like(plat))
    assert len({float(np.abs(r.platform).sum()) for r in got}) == len(got)   # all distinct

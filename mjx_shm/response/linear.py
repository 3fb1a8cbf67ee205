"""Seat-to-body gains of the linearised model: settle, linearise the step exactly, and
evaluate the frequency response on the gains' bins (issue 33).

The simulated body is a discrete-time system: one physics step maps the state
x = (qpos, qvel, friction deflections z) and the platform's displacement d and velocity v
(`simulate.physics.signal.translation`, along x, y, z) to the next state. About the settled state x*
(`simulate.engines.native.NativeSimulator.settle_rows`, the settling every CPU run uses; qvel = 0)
its first-order model is

    dx_{s+1} = A dx_s + B_d d_s + B_v v_s,      y_s = C dx_s,

with A, B_d, B_v the exact Jacobians of the step (`response.dual`, forward-mode dual numbers
through the very scalar program the native C step and the GPU kernel run: `simulate.physics.tree`,
`simulate.physics.contact.contact_wrenches`, `simulate.physics.contact.pair_contact`) and C that of the
recorded responses (`rollout.Responses`: segment translations from the settled position, and
the Cardan angles of R_settled^T R, whose derivative at R = R_settled is (S_21, -S_20, S_10) of
S = R_settled^T dR). The state is recorded before the step that reads the same instant's
platform motion, so y_s pairs with d_s as in a simulated record.

For platform motion d_s = e^{i w s dt} along one axis (so v_s = i w d_s, as the multisine's
exact velocity), the steady state is dx_s = X e^{i w s dt} with

    H(f) = C (z I - A)^-1 (B_d + i w B_v),     z = e^{i w dt},  w = 2 pi f,

the gain in m/m or rad/m of displacement, phase that of the output relative to the input:
what the Welch H1 estimate of a simulated record (`response.spectra`) estimates, without
leakage, transients or nonlinearity, and with coherence 1. H is evaluated by the modal
form of A (`numpy.linalg.eig`, batched over parameter sets); a set whose modal form is not
accurate at two check frequencies (nearly defective A) is solved directly at every bin.

Contacts are linearised sticking. A settled contact below its Coulomb limit sticks, and its
derivative is the shear spring's; one exactly at the limit (the backrest of some parameter
sets settles there: it slid while settling and stopped at the cap) is not differentiable,
and the slipping branch is not its small-amplitude motion either: after the first loading
increment slips, the oscillating shear force stays within the cap (elastic shakedown), so it
sticks. Measured: 10 of 16 random grid sets settle with a backrest contact within 1 % of
its cap; differentiated on the slipping branch, 4 of them missed the simulated vertical and
fore-aft gains at 0.03 m/s^2 rms by 0.6-55 % (median over the band), on the sticking one by
<= 1.0 % (docs/linear.md). So the step is differentiated with the friction coefficients at
`STICKING_FRICTION` (the settled state is the real one).

It is the small-amplitude limit of the model. Where the seat motion makes contacts slip
(lateral motion at 0.3 m/s^2 rms: the backrest friction near its Coulomb limit) it is not
the model's response; docs/linear.md has the measured agreement.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses

import numpy as np

from mjx_shm.model import names
from mjx_shm.response import dual, spectra
from mjx_shm.simulate.engines import native
from mjx_shm.simulate.physics import contact, tree
from mjx_shm.simulate.engines.rollout import SimConfig

N_OUTPUTS = len(names.RESPONSE_SEGMENTS) * len(names.DOFS)   # 18: segment-major, DOFS order
# Names this version of the linearisation in evaluator fingerprints, so results of an
# earlier one are never resumed as if they were this one's.
LINEAR_VERSION = "2026-12-22: exact step Jacobians (dual numbers), contacts sticking, modal H"
# Friction coefficient of every pair in the linearised step: the Coulomb cap out of reach, so
# each touching contact is linearised sticking (its shear spring; module docstring).
STICKING_FRICTION = 1e12
ROWS_PER_PASS = 64        # parameter sets per dual-number pass (amortises its Python cost)
MODAL_RTOL = 1e-8         # modal H against a direct solve at the check bins


@dataclasses.dataclass(frozen=True)
class StateSpace:
    """The linearised step of S parameter sets (batch axis first).

    State deviations dx = (qpos (nq), qvel (nv), z (P x 3)) from the settled state; inputs
    the platform's displacement (m) and velocity (m/s) along x, y, z at the step; outputs the
    18 responses (`names.RESPONSE_SEGMENTS` x `names.DOFS`, m and rad).

    Attributes:
      a: (S, n, n) d x_{s+1} / d x_s.
      b_disp: (S, n, 3) d x_{s+1} / d (platform displacement).
      b_vel: (S, n, 3) d x_{s+1} / d (platform velocity).
      c: (S, 18, n) d y_s / d x_s.
      dt: physics step (s).
      settled: (S, n) the state linearised about (qvel = 0).
      residual: (S, n) step(settled) - settled, contacts sticking: how far from rest
        settling stopped.
      settle_time: (S,) s the settling took.
      at_rest: (S,) bool, settling stopped at rest (every |qvel| below `settle_tol`), not at
        `settle_time`'s cap: only then is `settled` a state to linearise about.
    """

    a: np.ndarray
    b_disp: np.ndarray
    b_vel: np.ndarray
    c: np.ndarray
    dt: float
    settled: np.ndarray
    residual: np.ndarray
    settle_time: np.ndarray
    at_rest: np.ndarray

    @property
    def n_sets(self) -> int:
        return self.a.shape[0]

    def rows(self, index) -> StateSpace:
        """The sets `index` (a slice or index array) of this batch."""
        return dataclasses.replace(self, **{f: getattr(self, f)[index] for f in (
            "a", "b_disp", "b_vel", "c", "settled", "residual", "settle_time", "at_rest")})

    def finite(self) -> np.ndarray:
        """(S,) bool: every matrix entry finite."""
        return np.all([np.isfinite(m).all(axis=(1, 2)) for m in
                       (self.a, self.b_disp, self.b_vel, self.c)], axis=0)

    def growth_rate(self) -> np.ndarray:
        """(S,) 1/s: ln of A's spectral radius per second (> 0: a mode grows; +inf where A is
        not finite)."""
        out = np.full(self.n_sets, np.inf)
        ok = self.finite()
        if ok.any():
            radius = np.abs(np.linalg.eigvals(self.a[ok])).max(axis=-1)
            out[ok] = np.log(radius) / self.dt
        return out


class Linearizer:
    """Settles parameter sets and linearises the step about each settled state.

    Args:
      config: simulation settings (time step, settling, contact law).
      model, fixed: the scene and fixed parameters (default: the bundled model).
      threads: worker threads for settling and the dual-number passes (None: one per core).
      rows_per_pass: parameter sets per dual-number pass.

    Raises:
      native.NativeUnavailable: no C compiler for the settling.
    """

    def __init__(self, config: SimConfig = SimConfig(), model=None, fixed=None,
                 threads: int | None = None, rows_per_pass: int = ROWS_PER_PASS):
        self.config = config
        self.native = native.NativeSimulator(config, model, fixed, threads=threads)
        self.tree = self.native.tree
        self.geom = self.native.geom
        self._pairs = [dict(self.geom.pair(p), friction=STICKING_FRICTION)
                       for p in range(self.geom.n_pairs)]
        self._bodies = [int(b) for b in self.native.response_bodies]
        self.rows_per_pass = int(rows_per_pass)
        self.n_state = self.tree.nq + self.tree.nv + 3 * self.geom.n_pairs
        self._pool = None

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
        self.native.close()

    # ---- the step on any scalar type ----------------------------------------------------
    def step(self, q, v, z, stiff, damp, k, c, px, pv):
        """One physics step (the native step's program, `native.step_source`, with every
        contact sticking: `STICKING_FRICTION`): tuples of scalars in, (next q, v, z as flat
        tuples, kinematics of the state it started from)."""
        tm = self.tree
        kin = tree.kinematics(tm, q)
        vel, acc = tree.velocities(tm, kin, v)
        wrenches, zn = contact.contact_wrenches(self.geom, self._pairs, self.config.contact_law,
                                              self.config.timestep, kin, vel, k, c, px, pv, z)
        qn, vn = tree.euler_step(tm, q, v, stiff, damp, wrenches, kin=kin, vel_acc=(vel, acc))
        return qn, vn, tuple(x for zp in zn for x in zp), kin

    def responses(self, kin, ref_mat):
        """The 18 recorded responses of kinematics `kin` to first order about the settled
        pose (translations as positions; `ref_mat[b]` the settled orientation of body b):
        position components and (S_21, -S_20, S_10) of S = ref_mat^T R per body."""
        out = []
        for b in self._bodies:
            r0, r = ref_mat[b], kin.xmat[b]
            rel = [[tree.dot([r0[k][i] for k in range(3)], [r[k][j] for k in range(3)])
                    for j in range(3)] for i in range(3)]
            out += list(kin.xpos[b]) + [rel[2][1], -rel[2][0], rel[1][0]]
        return out

    # ---- batches ----------------------------------------------------------------------------
    def state_space(self, thetas) -> StateSpace:
        """Settles each row of `thetas` (N, 32) and linearises its step (module docstring)."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
        q, z, t_settle, at_rest = self.native.settle_rows(thetas)
        n_rows = len(thetas)
        x = np.concatenate([q, np.zeros((n_rows, self.tree.nv)), z.reshape(n_rows, -1)], axis=1)
        joints = [self.native.joint_arrays(t) for t in thetas]
        stiff = np.stack([j[0] for j in joints])
        damp = np.stack([j[1] for j in joints])
        k, c = self.native.coefficients(thetas)
        size = max(1, min(self.rows_per_pass, -(-n_rows // self.native.threads)))
        chunks = [slice(i, i + size) for i in range(0, n_rows, size)]
        parts = self.map(lambda s: self._linearise(x[s], stiff[s], damp[s], k[s], c[s]), chunks)
        cat = lambda i: np.concatenate([p[i] for p in parts])             # noqa: E731
        n = self.n_state
        jac = cat(1)
        return StateSpace(a=jac[:, :n, :n], b_disp=jac[:, :n, n:n + 3],
                          b_vel=jac[:, :n, n + 3:], c=jac[:, n:, :n], dt=self.config.timestep,
                          settled=x, residual=cat(0)[:, :n] - x, settle_time=t_settle,
                          at_rest=at_rest)

    def map(self, fn, items) -> list:
        """fn over items on the linearizer's threads (in this thread for one item)."""
        items = list(items)
        if self.native.threads == 1 or len(items) == 1:
            return [fn(item) for item in items]
        if self._pool is None:
            self._pool = cf.ThreadPoolExecutor(self.native.threads,
                                               thread_name_prefix="mjx_shm-linear")
        return list(self._pool.map(fn, items))

    def gains(self, ss: StateSpace, freqs, motions=names.MOTIONS, mask=None
              ) -> dict[str, spectra.GainsArrays]:
        """`gains` of `ss`, its sets in chunks over the threads (LAPACK releases the GIL)."""
        n = ss.n_sets
        size = max(1, -(-n // self.native.threads))
        parts = self.map(lambda s: gains(ss.rows(s), freqs, motions, mask),
                         [slice(i, i + size) for i in range(0, n, size)])
        return {m: spectra.GainsArrays(parts[0][m].freqs, *(
            np.concatenate([getattr(p[m], f) for p in parts])
            for f in ("gain", "phase_deg", "coherence"))) for m in motions}

    def _linearise(self, x, stiff, damp, k, c):
        """One dual-number pass over the step of B rows: (values (B, n + 18), Jacobian
        (B, n + 18, n + 6)) of (next state, responses) in (state, platform d, v)."""
        tm, n_pairs, n = self.tree, self.geom.n_pairs, self.n_state
        b = x.shape[0]
        n_seeds = n + 6
        xs = dual.seeds(x, n_seeds)
        zero = np.zeros((b, 3))
        px, pv = dual.seeds(zero, n_seeds, n), dual.seeds(zero, n_seeds, n + 3)
        q, v, zz = xs[:tm.nq], xs[tm.nq:tm.nq + tm.nv], xs[tm.nq + tm.nv:]
        zz = tuple(zz[3 * p:3 * p + 3] for p in range(n_pairs))
        cols = lambda a: tuple(a[:, j] for j in range(a.shape[1]))        # noqa: E731
        qn, vn, zn, kin = self.step(q, v, zz, cols(stiff), cols(damp), cols(k), cols(c), px, pv)
        ref_mat = {bd: tuple(tuple(e.v if isinstance(e, dual.Dual) else e for e in row)
                             for row in kin.xmat[bd]) for bd in self._bodies}
        outs = list(qn) + list(vn) + list(zn) + self.responses(kin, ref_mat)
        return dual.values_and_jacobian(outs, n_seeds, b)


# ---- frequency response -----------------------------------------------------------------------

def frequency_response(ss: StateSpace, freqs, axes=(0, 1, 2)) -> np.ndarray:
    """H(f) of every set, platform axis and output (module docstring).

    Args:
      ss: the linearised sets.
      freqs: (F,) Hz.
      axes: platform axes (0 x, 1 y, 2 z) to evaluate.

    Returns:
      (S, len(axes), 18, F) complex; nan for a set whose state space is not finite.
    """
    freqs = np.asarray(freqs, dtype=float)
    w = 2.0 * np.pi * freqs                                          # (F,)
    zf = np.exp(1j * w * ss.dt)                                      # (F,)
    axes = tuple(int(a) for a in axes)
    out = np.full((ss.n_sets, len(axes), N_OUTPUTS, len(freqs)), np.nan, complex)
    ok = np.flatnonzero(ss.finite())
    if ok.size == 0 or len(freqs) == 0:
        return out
    a, c = ss.a[ok], ss.c[ok]
    u = np.concatenate([ss.b_disp[ok][:, :, axes], ss.b_vel[ok][:, :, axes]], axis=2)
    lam, vec = np.linalg.eig(a)                                      # (S, n), (S, n, n)
    lam, vec = lam.astype(complex), vec.astype(complex)
    try:
        um = np.linalg.solve(vec, u.astype(complex))                 # (S, n, 2 axes)
    except np.linalg.LinAlgError:                                    # singular eigenvectors
        um = np.full(u.shape, np.nan, complex)
    cm = c @ vec                                                     # (S, 18, n)
    pole = 1.0 / (zf[None, None, :] - lam[:, :, None])               # (S, n, F)
    na = len(axes)
    for j in range(na):
        drive = um[:, :, j, None] + 1j * w[None, None, :] * um[:, :, na + j, None]  # (S, n, F)
        out[ok, j] = cm @ (drive * pole)                             # (S, 18, F)
    check = np.unique([0, len(freqs) // 2])
    direct = _direct(a, c, u, zf[check], w[check], na)               # (S, na, 18, 2)
    scale = np.abs(direct).max(axis=(1, 2, 3)) + 1e-300
    err = np.abs(out[ok][..., check] - direct).max(axis=(1, 2, 3)) / scale
    for i in np.flatnonzero(~(err <= MODAL_RTOL)):                   # nan compares False
        out[ok[i]] = _direct(a[i:i + 1], c[i:i + 1], u[i:i + 1], zf, w, na)[0]
    return out


def _direct(a, c, u, zf, w, na):
    """H by one linear solve per set and bin: (S, na, 18, F)."""
    n = a.shape[-1]
    m = zf[None, :, None, None] * np.eye(n) - a[:, None]             # (S, F, n, n)
    rhs = u[:, None, :, :na] + 1j * w[None, :, None, None] * u[:, None, :, na:]  # (S, F, n, na)
    x = np.linalg.solve(m, rhs)                                      # (S, F, n, na)
    return np.einsum("son,sfna->saof", c, x)


def gains(ss: StateSpace, freqs, motions=names.MOTIONS, mask=None
          ) -> dict[str, spectra.GainsArrays]:
    """Gains of each of `motions` on `freqs` in the `spectra.GainsArrays` layout (S, 3, 6, F):
    |H|, its phase in degrees, coherence 1 (a linear system without noise); bins outside
    `mask` (F,) bool (default: all) are nan. One modal decomposition serves every motion."""
    freqs = np.asarray(freqs, dtype=float)
    mask = np.ones(len(freqs), bool) if mask is None else np.asarray(mask, bool)
    axes = [names.MOTION_AXIS[m] for m in motions]
    h = np.full((ss.n_sets, len(axes), N_OUTPUTS, len(freqs)), np.nan, complex)
    h[..., mask] = frequency_response(ss, freqs[mask], axes)
    h = h.reshape(h.shape[:2] + (len(names.RESPONSE_SEGMENTS), len(names.DOFS), len(freqs)))
    gain = np.abs(h)
    phase = np.degrees(np.angle(h))
    coherence = np.where(np.isfinite(gain), 1.0, np.nan)
    return {m: spectra.GainsArrays(freqs=freqs, gain=gain[:, j], phase_deg=phase[:, j],
                                   coherence=coherence[:, j]) for j, m in enumerate(motions)}

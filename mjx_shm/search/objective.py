"""The gradient refinement's objective: a parameter vector's criterion as one pure JAX
function, and its derivatives (docs/refine.md).

    theta -> settle (fixed length) -> shake in each motion -> Welch H1 gains -> criterion,

summed over the chosen motions (the grid loop's "total"). It reuses the rollout's physics step
(`rollout.Simulator.physics_step` and `shake_step`: MJX stages + penalty contact), the gains
(`spectra`) and the criteria (`criteria`), so at equal settings it is the grid search's
criterion except for one deliberate change: the settling phase always runs its full length.
The rollout freezes a body once every |qvel| < settle_tol; the step at which that happens is
a discrete function of theta, so the settled state (and everything after it) jumps when theta
crosses a switching point. A fixed-length settle with the same extra damping is smooth in
theta.

Derivatives (measured in bench/GRADIENTS.md): "reverse" is `jax.value_and_grad` with the time
loops split into `jax.checkpoint`ed chunks of `remat_chunk` steps (memory ~ steps/chunk saved
states + one chunk of residuals); "forward" pushes one tangent per free parameter through
`jax.jvp`, one after another, memory independent of the horizon.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_shm.criterion import criteria as criteria_lib
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names
from mjx_shm.response import spectra
from mjx_shm.search.bounds import Bounds
from mjx_shm.search.evaluate import noisy_gains_table, welch_for
from mjx_shm.search.settings import BAND, MODES
from mjx_shm.simulate.engines import mujoco_c, rollout
from mjx_shm.simulate.engines.mjx_quiet import mjx
from mjx_shm.simulate.settings import SimSettings

REMAT_CHUNK = 1             # checkpoint every physics step (fastest on CPU; GRADIENTS.md)


# --- Checkpointed rollout. -------------------------------------------------------------------

def chunked_scan(step: Callable, carry, xs, chunk: int | None):
    """`jax.lax.scan(step, carry, xs)`, optionally rematerialised.

    Args:
      step: (carry, x) -> (carry, y).
      carry: initial carry.
      xs: pytree of arrays with leading axis T.
      chunk: None: a flat scan (reverse mode stores every step's residuals); 1: a flat scan
        of `jax.checkpoint`ed steps (stores every step's carry); k > 1: a scan over T // k
        checkpointed chunks of k steps (stores T / k carries and one chunk's residuals), then
        the remaining T % k steps.

    Returns:
      (carry, ys) as `jax.lax.scan`.
    """
    if chunk is None:
        return jax.lax.scan(step, carry, xs)
    if chunk == 1:
        return jax.lax.scan(jax.checkpoint(step), carry, xs)
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    n_full = n // chunk * chunk
    head = jax.tree_util.tree_map(lambda x: x[:n_full].reshape(n // chunk, chunk, *x.shape[1:]), xs)

    @jax.checkpoint
    def block(c, x):
        return jax.lax.scan(step, c, x)

    carry, ys = jax.lax.scan(block, carry, head)
    ys = jax.tree_util.tree_map(lambda y: y.reshape(n_full, *y.shape[2:]), ys)
    if n_full < n:
        tail = jax.tree_util.tree_map(lambda x: x[n_full:], xs)
        carry, ys_tail = jax.lax.scan(jax.checkpoint(step), carry, tail)
        ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), ys, ys_tail)
    return carry, ys


def settle(sim: rollout.Simulator, theta, chunk: int | None = REMAT_CHUNK):
    """Settled Data of one parameter vector: `settle_time` of gravity loading with the extra
    settling damping, never frozen (smooth in theta; module docstring)."""
    cfg = sim.config
    mx = sim.model_for(theta)
    mx_settle = mx.replace(dof_damping=mx.dof_damping + jnp.asarray(sim.settle_damping))
    k, c = sim.contact_params(theta)
    zero = jnp.zeros(3)
    n_steps = max(1, int(round(cfg.settle_time / cfg.timestep)))

    def step(state, _):
        return sim.physics_step(mx_settle, *state, k, c, zero, zero), None

    d0 = mjx.make_data(mx)
    z0 = jnp.zeros((sim.geom.n_pairs, 3), d0.qpos.dtype)
    (d, z), _ = chunked_scan(step, (d0, z0), jnp.arange(n_steps), chunk)
    return rollout.Settled(mjx.fwd_position(mx, d.replace(qvel=jnp.zeros_like(d.qvel))), z)


def excite(sim: rollout.Simulator, theta, settled, disp, vel, axis,
           chunk: int | None = REMAT_CHUNK):
    """Responses of one settled body to one platform motion; as `Simulator._excite_one`.

    Returns:
      segments (n_samples, 3, 6), platform (n_samples,), diverged ().
    """
    cfg = sim.config
    mx = sim.model_for(theta)
    k, c = sim.contact_params(theta)
    sub = cfg.substeps
    n_samples = disp.shape[0] // sub
    n = n_samples * sub

    def step(carry, x):
        state, diverged = carry
        p, v, end_of_sample = x
        state, diverged, seg = sim.shake_step(mx, k, c, settled, state, diverged, p * axis,
                                              v * axis, end_of_sample)
        return (state, diverged), seg

    end = (np.arange(n) % sub) == sub - 1
    xs = (disp[:n], vel[:n], jnp.asarray(end))
    (_, diverged), segs = chunked_scan(
        step, ((settled.data, settled.bristle), jnp.array(False)), xs, chunk)
    segs = segs[sub - 1::sub]
    segs = jnp.where(diverged, jnp.zeros_like(segs), segs)
    return segs, disp[sub - 1:n:sub], diverged


# --- The objective. --------------------------------------------------------------------------

def _add_cotangents(a, b):
    """Sum of two Data cotangents (integer leaves carry float0 zeros: keep one)."""
    return jax.tree_util.tree_map(
        lambda x, y: x if x.dtype == jax.dtypes.float0 else x + y, a, b)


class Objective:
    """Criterion of a parameter vector against a reference, as a differentiable function.

    `criteria(theta)` is the whole chain as one pure JAX function (jit, grad, jvp all apply).
    `value_and_grad(theta, mode)` computes the same values and derivatives stage by stage,
    each stage compiled once: settle, then per motion excite+gains (the platform signal is a
    traced argument, so the three motions share one compiled program), then the criterion.
    Reverse mode chains `jax.vjp` of the stages (the settled state's cotangents of all motions
    are summed before the settle's vjp); forward mode chains `jax.jvp`, one tangent at a time.
    That is the same derivative as `jax.grad(criteria)` at about a quarter of its compile time
    for three motions (one settle and one excite program instead of one per motion).

    Args:
      settings: simulation settings (duration, settle time, sample rate, signal seed; the
        backend is always MJX here). Always the long record (`SimSettings.long_record`):
        the gradient runs through one MJX rollout per motion, not an ensemble's K.
      reference: the reference gains.
      motions: seat motions whose criteria are summed.
      criterion: "new" (Eqs 6.1-6.4) or "original" (Eqs 3.2-3.7).
      g_ref: Eq 3.2 weighting (original criterion only; None: its default).
      band: criterion band (lo, hi] Hz.
      remat_chunk: `chunked_scan` chunk for the rollout (None: no rematerialisation).
    """

    def __init__(self, settings: SimSettings, reference: reference_lib.Reference,
                 motions: Sequence[str] = names.MOTIONS, criterion: str = "new",
                 g_ref: float | None = None, band=BAND, remat_chunk: int | None = REMAT_CHUNK):
        for m in motions:
            if m not in names.MOTIONS:
                raise ValueError(f"unknown motion {m!r}; valid: {', '.join(names.MOTIONS)}")
        settings = settings.long_record()
        self.settings = settings
        self.motions = tuple(motions)
        self.criterion_name = criterion
        self.band = tuple(float(b) for b in band)
        self.remat_chunk = remat_chunk
        config = dataclasses.replace(settings.sim_config(), settle_tol=0.0)
        self.sim = rollout.Simulator(config)
        self.welch = welch_for(settings)
        self.freqs = self.welch.freqs()
        fn = criteria_lib.get_criterion(criterion)
        kw = {"g_ref": g_ref} if (criterion == "original" and g_ref is not None) else {}
        self._criterion_fn = lambda gain, ref, motion: fn(gain, ref, self.freqs, motion,
                                                          band=self.band, **kw)
        in_band = np.asarray(spectra.band_mask(self.freqs, *self.band))
        self._inputs = {}
        for m in self.motions:
            sig = settings.signal(m)
            axis = np.zeros(3)
            axis[names.MOTION_AXIS[m]] = 1.0
            ref = np.asarray(reference_lib.reference_arrays(reference, m, self.freqs,
                                                            band=self.band))
            self._inputs[m] = dict(signal=(np.asarray(sig.displacement),
                                           np.asarray(sig.velocity), axis),
                                   ref=ref, keep=np.isfinite(ref) & in_band[None, None, :])
        self._compiled: dict = {}
        self.n_calls = {"settle": 0, "excite": 0}      # simulations run by value_and_grad

    # ---- the pure chain ----
    def _settle(self, theta):
        with jax.numpy_rank_promotion("allow"):     # MJX relies on rank promotion
            return settle(self.sim, theta, self.remat_chunk)

    def _gains(self, theta, settled, disp, vel, axis):
        """(3, 6, F) gains and the diverged flag of one motion's signal."""
        with jax.numpy_rank_promotion("allow"):
            segs, plat, diverged = excite(self.sim, theta, settled, disp, vel, axis,
                                          self.remat_chunk)
            return spectra.gains_for_responses(plat, segs[None], self.welch).gain[0], diverged

    def _criterion(self, gain, motion: str):
        keep = self._inputs[motion]["keep"]
        # Bins the criterion never reads (outside the band, or where the reference is nan)
        # still enter its arithmetic; their gradient would be 0 * nan = nan.
        gain = jnp.where(keep, gain, jax.lax.stop_gradient(gain))
        return self._criterion_fn(gain[None], jnp.asarray(self._inputs[motion]["ref"]),
                                  motion)[0]

    def criteria(self, theta) -> jax.Array:
        """(M,) criteria of `theta` (32,) in `self.motions`; +inf where diverged. Pure."""
        settled = self._settle(theta)
        out = []
        for m in self.motions:
            disp, vel, axis = (jnp.asarray(x) for x in self._inputs[m]["signal"])
            g, diverged = self._gains(theta, settled, disp, vel, axis)
            out.append(jnp.where(diverged, jnp.inf, self._criterion(g, m)))
        return jnp.stack(out)

    def total(self, theta) -> jax.Array:
        """Sum of `criteria(theta)`: the scalar that is minimised."""
        return jnp.sum(self.criteria(theta))

    # ---- staged derivatives ----
    def _jit(self, name: str):
        if name not in self._compiled:
            excite_gain = lambda th, d, sig: self._gains(th, d, *sig)[0]  # noqa: E731
            fns = {
                "settle": jax.jit(self._settle),
                "gains": jax.jit(lambda th, d, sig: self._gains(th, d, *sig)),
                "settle_vjp": jax.jit(lambda th, ct: jax.vjp(self._settle, th)[1](ct)[0]),
                "gains_vjp": jax.jit(lambda th, d, sig, ct: jax.vjp(
                    lambda th, d: excite_gain(th, d, sig), th, d)[1](ct)),
                "settle_jvp": jax.jit(lambda th, t: jax.jvp(self._settle, (th,), (t,))),
                "gains_jvp": jax.jit(lambda th, d, sig, t, dd: jax.jvp(
                    lambda th, d: self._gains(th, d, *sig), (th, d), (t, dd))),
            }
            for m in self.motions:
                fns[f"criterion/{m}"] = jax.jit(jax.value_and_grad(
                    functools.partial(self._criterion, motion=m)))
            self._compiled.update(fns)
        return self._compiled[name]

    def evaluate(self, theta) -> jax.Array:
        """(M,) criteria of `theta` with the compiled stages (no derivatives)."""
        theta = jnp.asarray(theta)
        settled = self._jit("settle")(theta)
        out = []
        for m in self.motions:
            sig = tuple(jnp.asarray(x) for x in self._inputs[m]["signal"])
            g, diverged = self._jit("gains")(theta, settled, sig)
            c, _ = self._jit(f"criterion/{m}")(g)
            out.append(jnp.where(diverged, jnp.inf, c))
        return jnp.stack(out)

    def value_and_grad(self, theta, mode: str = "reverse", tangents=None):
        """Criteria and derivatives of the total, stage by stage (class docstring).

        Args:
          theta: (32,) parameter vector.
          mode: "reverse" (the full (32,) gradient) or "forward" (derivatives along
            `tangents`).
          tangents: (P, 32) directions for forward mode (default: the 32 unit vectors).

        Returns:
          (criteria (M,) with +inf where diverged, grad): grad is (32,) in reverse mode, (P,)
          directional derivatives in forward mode; nan where a motion diverged.
        """
        theta = jnp.asarray(theta)
        sigs = {m: tuple(jnp.asarray(x) for x in self._inputs[m]["signal"])
                for m in self.motions}
        if mode == "reverse":
            settled = self._jit("settle")(theta)
            self.n_calls["settle"] += 1
            crit, grad, ct_settled = [], jnp.zeros_like(theta), None
            for m in self.motions:
                g, diverged = self._jit("gains")(theta, settled, sigs[m])
                c, ct_g = self._jit(f"criterion/{m}")(g)
                ct_th, ct_d = self._jit("gains_vjp")(theta, settled, sigs[m], ct_g)
                self.n_calls["excite"] += 1
                crit.append(jnp.where(diverged, jnp.inf, c))
                grad = grad + jnp.where(diverged, jnp.nan, ct_th)
                ct_settled = ct_d if ct_settled is None else _add_cotangents(ct_settled, ct_d)
            grad = grad + self._jit("settle_vjp")(theta, ct_settled)
            return jnp.stack(crit), grad
        if mode != "forward":
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        tangents = jnp.eye(theta.size, dtype=theta.dtype) if tangents is None else tangents
        crit, derivs = None, []
        for t in jnp.asarray(tangents):
            settled, d_settled = self._jit("settle_jvp")(theta, t)
            self.n_calls["settle"] += 1
            cs, dc = [], jnp.zeros((), theta.dtype)
            for m in self.motions:
                (g, diverged), (dg, _) = self._jit("gains_jvp")(theta, settled, sigs[m], t,
                                                                 d_settled)
                c, ct_g = self._jit(f"criterion/{m}")(g)
                self.n_calls["excite"] += 1
                cs.append(jnp.where(diverged, jnp.inf, c))
                dc = dc + jnp.where(diverged, jnp.nan, jnp.vdot(ct_g, dg))
            crit = jnp.stack(cs)
            derivs.append(dc)
        return crit, jnp.stack(derivs)


def value_and_grad(loss: Callable, mode: str = "reverse") -> Callable:
    """((value, aux), gradient) of `loss: z (P,) -> (scalar, aux)` as ONE jitted program.

    The monolithic alternative to `Objective.value_and_grad` (bench/GRADIENTS.md compares
    them). Modes:
      "reverse": `jax.value_and_grad`.
      "forward": one jitted `jax.jvp` (a single tangent), called from Python once per
        parameter (a `lax.map` over tangents nests the time loop in a loop, which XLA:CPU
        runs several times slower).
      "forward_vmap": the P tangents at once (`jax.vmap` over `jax.jvp`, the primal computed
        once); batched tangents run slowly on CPU.
    """
    if mode == "reverse":
        return jax.jit(jax.value_and_grad(loss, has_aux=True))
    if mode == "forward":
        jvp = jax.jit(lambda z, t: jax.jvp(loss, (z,), (t,)))

        def vg(z):
            z = jnp.asarray(z)
            out, grads = None, []
            for t in jnp.eye(z.shape[-1], dtype=z.dtype):
                out, (d_value, _) = jvp(z, t)
                grads.append(d_value)
            return out, jnp.stack(grads)

        return vg
    if mode == "forward_vmap":
        def vg(z):
            def one(t):
                primal, (d_value, _) = jax.jvp(loss, (z,), (t,))
                return primal, d_value

            return jax.vmap(one, out_axes=(None, 0))(jnp.eye(z.shape[-1], dtype=z.dtype))

        return jax.jit(vg)
    raise ValueError(f"mode must be one of reverse, forward, forward_vmap; got {mode!r}")


def make_value_and_grad(objective: Objective, bounds: Bounds, base, mode: str = "reverse"):
    """z -> ((total, criteria), d total / d z) with the staged derivatives of `objective`.

    Reverse mode maps the (32,) gradient through the transform's Jacobian (diagonal:
    d theta_i / d z_i); forward mode pushes its P columns as tangents.
    """
    base = jnp.asarray(base)
    embed = jax.jit(lambda z: bounds.embed(z, base))
    # d theta / d z: (32, P), nonzero only at (index[i], i).
    jac = jax.jit(jax.jacfwd(lambda z: bounds.embed(z, base)))

    def vg(z):
        z = jnp.asarray(z)
        theta, j = embed(z), jac(z)
        if mode == "reverse":
            crit, g_theta = objective.value_and_grad(theta, "reverse")
            grad = g_theta @ j
        else:
            crit, grad = objective.value_and_grad(theta, "forward", tangents=j.T)
        return (jnp.sum(crit), crit), grad

    return vg


def synthetic_reference(settings: SimSettings, theta, motions: Sequence[str] = names.MOTIONS,
                        noise: float = 0.0, seed: int = 0) -> reference_lib.Reference:
    """A SYNTHETIC reference: the model's own gains at `theta`, as `Objective` computes them.

    Simulated with the MuJoCo C backend (no JAX compilation; the same model, contact and
    signal, ~1e-10 m from MJX) with the fixed-length settle of `Objective`, so the objective
    of `theta` against its noise-free reference is 0 up to that round-off.
    """
    csim = mujoco_c.CSimulator(dataclasses.replace(settings.sim_config(), settle_tol=0.0))
    theta = np.asarray(theta, dtype=float)
    df = noisy_gains_table(lambda m: csim.simulate(theta, settings.signal(m)), motions,
                           welch_for(settings), seed, noise, "given")
    table = reference_lib.validate_reference(df.drop(columns=["source"]))
    return reference_lib.Reference(table=table, synthetic=True,
                                   meta={"note": "SYNTHETIC: model gains (mjx_shm.search.objective)"})

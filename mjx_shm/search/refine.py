"""Gradient refinement: Adam (optax) on bounded parameters through the differentiable MJX rollout.

The objective is one pure JAX function of the 32-parameter vector:

    theta -> settle (fixed length) -> shake in each motion -> Welch H1 gains -> criterion,

summed over the chosen motions (the grid loop's "total"). It reuses the rollout's physics step
(`rollout.Simulator._step`: MJX stages + penalty contact), the gains (`spectra`) and the
criteria (`criteria`), so at equal settings it is the grid search's criterion except for one
deliberate change: the settling phase always runs its full length. The rollout freezes a body
once every |qvel| < settle_tol; the step at which that happens is a discrete function of theta,
so the settled state (and everything after it) jumps when theta crosses a switching point.
A fixed-length settle with the same extra damping is smooth in theta. See docs/refine.md.

Bounded transform (`Bounds`): each free parameter i has bounds [lo_i, hi_i] from
`params.GRID_TABLE` (Tables 3-5 / 4-1) and an unconstrained coordinate z_i:
  * stiffnesses (lo > 0): log-space,  theta = exp(log lo + (log hi - log lo) sigmoid(z));
  * dampings (lo = 0):    linear,     theta = lo + (hi - lo) sigmoid(z).
Log-space makes a step in z a relative change of a stiffness over its two-decade range, so one
learning rate suits all parameters. Start values on or outside a bound are moved inside to
sigmoid(z) in [BOUND_EPS, 1 - BOUND_EPS].

Derivatives (measured in bench/GRADIENTS.md): "reverse" is `jax.value_and_grad` with the time
loops split into `jax.checkpoint`ed chunks of `remat_chunk` steps (memory ~ steps/chunk saved
states + one chunk of residuals); "forward" pushes one tangent per free parameter through
`jax.jvp`, one after another, memory independent of the horizon.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd

from mjx_shm.criterion import criteria as criteria_lib
from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names, params as params_lib
from mjx_shm.response import spectra
from mjx_shm.search.evaluate import welch_for
from mjx_shm.search.settings import (  # noqa: F401 - RefineSettings: refine's argument
    BAND, ITERATIONS, LEARNING_RATE, MODES, RefineSettings)
from mjx_shm.simulate import rollout
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.mjx_quiet import mjx

log = logging.getLogger(__name__)

BOUND_EPS = 1e-3            # start values are kept this far (in sigmoid units) inside a bound
REMAT_CHUNK = 1             # checkpoint every physics step (fastest on CPU; GRADIENTS.md)


# --- Bounded transform. ----------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Bounds:
    """Bounds and transform of the free parameters (see module docstring).

    Attributes:
      names: free parameter names, P of them.
      lower, upper: (P,) bounds (SI units).
      log: (P,) True where the transform is in log space (stiffnesses, lower > 0).
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    log: np.ndarray

    def __post_init__(self):
        lo, hi = (np.asarray(x, dtype=float) for x in (self.lower, self.upper))
        lg = np.asarray(self.log, dtype=bool)
        if not (lo.shape == hi.shape == lg.shape == (len(self.names),)):
            raise ValueError("Bounds: names, lower, upper and log must have the same length")
        if np.any(~(hi > lo)):
            raise ValueError(f"Bounds: upper must exceed lower for {list(self.names)}")
        if np.any(lg & ~(lo > 0)):
            raise ValueError("Bounds: log-space bounds need lower > 0")
        for n in self.names:
            if n not in names.PARAM_INDEX:
                raise ValueError(f"Bounds: unknown parameter {n!r}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "log", lg)

    @classmethod
    def from_table(cls, free: Sequence[str],
                   table: dict = params_lib.GRID_TABLE) -> "Bounds":
        """Bounds of `free` from the grid table; log space for stiffnesses (lower > 0)."""
        missing = [n for n in free if n not in table]
        if missing:
            raise ValueError(f"no bounds for {missing} in the grid table")
        lo = np.array([table[n][0] for n in free], dtype=float)
        hi = np.array([table[n][1] for n in free], dtype=float)
        return cls(tuple(free), lo, hi, (lo > 0) & np.array([n.startswith("S") for n in free]))

    @property
    def index(self) -> np.ndarray:
        """(P,) columns of the free parameters in a (32,) vector."""
        return np.array([names.PARAM_INDEX[n] for n in self.names], dtype=np.int64)

    def _ends(self):
        """Transform ends in the transformed space: log(bound) or bound."""
        safe = lambda b: np.log(np.where(self.log, b, 1.0))  # noqa: E731
        return (np.where(self.log, safe(self.lower), self.lower),
                np.where(self.log, safe(self.upper), self.upper))

    def to_theta(self, z):
        """Free parameter values (..., P) of unconstrained z (..., P); jnp, differentiable."""
        z = jnp.asarray(z)
        lo, hi, lg = (jnp.broadcast_to(x, z.shape) for x in (*self._ends(), self.log))
        s = lo + (hi - lo) * jax.nn.sigmoid(z)
        # exp only of the log-space entries (exp of a damping's value would overflow, and the
        # unselected branch's inf would turn its gradient into nan).
        return jnp.where(lg, jnp.exp(jnp.where(lg, s, 0.0)), s)

    def to_z(self, theta) -> np.ndarray:
        """z of free values (..., P), clipped to BOUND_EPS inside the bounds (NumPy)."""
        theta = np.asarray(theta, dtype=float)
        lo, hi = self._ends()
        s = np.where(self.log, np.log(np.maximum(theta, 1e-300)), theta)
        u = np.clip((s - lo) / (hi - lo), BOUND_EPS, 1.0 - BOUND_EPS)
        return np.log(u) - np.log1p(-u)

    def embed(self, z, base):
        """The (32,) vector `base` with the free entries set from z (P,)."""
        return jnp.asarray(base).at[self.index].set(self.to_theta(z))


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
    mx = sim._model_for(theta)
    mx_settle = mx.replace(dof_damping=mx.dof_damping + jnp.asarray(sim._settle_damping))
    k, c = sim._contact_coeffs(theta)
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
    mx = sim._model_for(theta)
    k, c = sim._contact_coeffs(theta)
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
        backend is always MJX here).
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
    from mjx_shm.search.evaluate import noisy_gains_table
    from mjx_shm.simulate import mujoco_c

    csim = mujoco_c.CSimulator(dataclasses.replace(settings.sim_config(), settle_tol=0.0))
    theta = np.asarray(theta, dtype=float)
    df = noisy_gains_table(lambda m: csim.simulate(theta, settings.signal(m)), motions,
                           welch_for(settings), seed, noise, "given")
    table = reference_lib.validate_reference(df.drop(columns=["source"]))
    return reference_lib.Reference(table=table, synthetic=True,
                                   meta={"note": "SYNTHETIC: model gains (mjx_shm.search.refine)"})


# --- The optimiser. --------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RefineResult:
    """Outcome of `refine`.

    Attributes:
      theta: (32,) best vector found over all starts and iterations.
      criterion: its objective value.
      history: one row per (start, iteration): `history_columns`.
      n_evaluations: objective evaluations (each with its gradient).
      wall_s: seconds, compilation included.
    """

    theta: np.ndarray
    criterion: float
    history: pd.DataFrame
    n_evaluations: int
    wall_s: float


def history_columns(motions: Sequence[str]) -> list[str]:
    return (["iteration", "start", "criterion", *[f"criterion_{m}" for m in motions],
             *names.PARAM_NAMES, "grad_norm", "learning_rate", "accepted", "wall_s"])


def start_points(theta0: np.ndarray, bounds: Bounds, n_starts: int, spread: float,
                 seed: int) -> np.ndarray:
    """(n_starts, P) z of the starts: theta0's z, then uniform within +-spread of it."""
    z0 = bounds.to_z(np.asarray(theta0)[bounds.index])
    rng = np.random.default_rng(seed)
    extra = z0 + rng.uniform(-spread, spread, size=(n_starts - 1, z0.size))
    return np.concatenate([z0[None], extra])


def refine(objective: Objective, theta0, settings: RefineSettings,
           on_history: Callable[[pd.DataFrame], None] | None = None,
           vg: Callable | None = None) -> RefineResult:
    """Minimise `objective.total` over `settings.params` with Adam on the bounded transform.

    Each iteration evaluates the objective and its gradient at the current z, records the row,
    and takes an Adam step. A step that lands on a diverged (or non-finite) point is undone
    and the start's learning rate halved. Starts run one after the other (unbatched jit is
    the fast path on CPU; bench/GRADIENTS.md).

    Args:
      objective: the criterion.
      theta0: (32,) start vector (fixed parameters keep its values).
      settings: see `RefineSettings`.
      on_history: called with the history so far after every iteration (the sweep step
        writes it to refine.parquet, `sweep.refine_step`); None: not called.
      vg: a compiled (value, grad) function of z to reuse (tests); None: built here.

    Returns:
      RefineResult.
    """
    t0 = time.perf_counter()
    bounds = Bounds.from_table(settings.params)
    base = jnp.asarray(np.asarray(theta0, dtype=float))
    if vg is None:
        vg = make_value_and_grad(objective, bounds, base, settings.mode)
    opt = optax.adam(1.0)                       # unit step; scaled per start below
    rows, n_eval = [], 0
    best = (np.inf, np.asarray(base))
    starts = start_points(np.asarray(base), bounds, settings.n_starts, settings.start_spread,
                          settings.seed)
    batched = settings.batch_starts
    if batched is None:
        batched = jax.default_backend() == "gpu" and settings.n_starts > 1
    if batched:
        return _refine_batched(objective, bounds, base, settings, starts, vg, on_history, t0)
    for s, z in enumerate(starts):
        z = jnp.asarray(z)
        state = opt.init(z)
        lr = settings.learning_rate
        prev = None                              # (z, state) before the last step
        for it in range(settings.iterations + 1):
            (value, per_motion), grad = vg(z)
            n_eval += 1
            value, grad, per_motion = float(value), np.asarray(grad), np.asarray(per_motion)
            ok = np.isfinite(value) and np.all(np.isfinite(grad))
            theta = np.asarray(bounds.embed(z, base))
            _record(rows, it, s, value, per_motion, objective.motions, theta, grad, lr, ok,
                    time.perf_counter() - t0)
            if ok and value < best[0]:
                best = (value, theta)
            if on_history is not None:
                on_history(pd.DataFrame(rows, columns=history_columns(objective.motions)))
            if it == settings.iterations:
                break
            if not ok:
                if prev is None:
                    break                        # the start itself diverged: nothing to do
                z, state = prev
                lr *= 0.5
                grad = prev_grad
            updates, new_state = opt.update(jnp.asarray(grad), state, z)
            prev, prev_grad = (z, state), grad
            z, state = z + lr * updates, new_state
    history = pd.DataFrame(rows, columns=history_columns(objective.motions))
    return RefineResult(theta=np.asarray(best[1]), criterion=float(best[0]), history=history,
                        n_evaluations=n_eval, wall_s=time.perf_counter() - t0)


def _refine_batched(objective, bounds, base, settings, starts, vg, on_history,
                    t0) -> RefineResult:
    """`refine` with all starts in one `jax.vmap`ped evaluation per iteration. Per start the
    same rules as the sequential loop: Adam state, learning rate, undo of a rejected step,
    and a start that diverges at its first point stops (its rows end there)."""
    opt = optax.adam(1.0)
    vg_all = jax.vmap(vg)
    n = len(starts)
    z = jnp.asarray(starts)
    state = jax.vmap(opt.init)(z)
    lr = np.full(n, settings.learning_rate)
    active = np.ones(n, dtype=bool)
    have_prev = np.zeros(n, dtype=bool)
    prev_z, prev_state, prev_grad = z, state, jnp.zeros_like(z)
    rows, n_eval, best = [], 0, (np.inf, np.asarray(base))
    pick = lambda mask, a, b: jax.tree_util.tree_map(     # noqa: E731 - per start: a or b
        lambda x, y: jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)
    for it in range(settings.iterations + 1):
        (value, per_motion), grad = vg_all(z)
        n_eval += int(active.sum())
        value, grad, per_motion = np.asarray(value), np.asarray(grad), np.asarray(per_motion)
        ok = np.isfinite(value) & np.all(np.isfinite(grad), axis=1)
        theta = np.asarray(jax.vmap(lambda zz: bounds.embed(zz, base))(z))
        wall = time.perf_counter() - t0
        for s in np.flatnonzero(active):
            _record(rows, it, int(s), float(value[s]), per_motion[s], objective.motions,
                    theta[s], grad[s], float(lr[s]), bool(ok[s]), wall)
            if ok[s] and value[s] < best[0]:
                best = (float(value[s]), theta[s])
        if on_history is not None:
            on_history(pd.DataFrame(rows, columns=history_columns(objective.motions)))
        if it == settings.iterations:
            break
        active &= ok | have_prev             # a start whose own point diverged stops
        if not active.any():
            break
        undo = jnp.asarray(~ok & active)
        z, state = pick(undo, prev_z, z), pick(undo, prev_state, state)
        grad = jnp.where(undo[:, None], prev_grad, jnp.asarray(grad))
        lr = np.where(~ok & active, lr * 0.5, lr)
        updates, new_state = jax.vmap(opt.update)(grad, state, z)
        prev_z, prev_state, prev_grad = z, state, grad
        have_prev[:] = True
        z, state = z + jnp.asarray(lr)[:, None] * updates, new_state
    history = pd.DataFrame(rows, columns=history_columns(objective.motions))
    history = history.sort_values(["start", "iteration"], kind="stable", ignore_index=True)
    return RefineResult(theta=np.asarray(best[1]), criterion=float(best[0]), history=history,
                        n_evaluations=n_eval, wall_s=time.perf_counter() - t0)


def _record(rows, it, start, value, per_motion, motions, theta, grad, lr, ok, wall) -> None:
    """Appends one history row (`history_columns`) and logs it."""
    rows.append(_row(it, start, value, per_motion, motions, theta,
                     float(np.linalg.norm(grad)) if ok else np.nan, lr, ok, wall))
    log.info("refine start %d it %d: criterion %.6g |grad| %.3g%s", start, it, value,
             rows[-1]["grad_norm"], "" if ok else " (rejected: step undone)")


def _row(it, start, value, per_motion, motions, theta, grad_norm, lr, ok, wall) -> dict:
    row = {"iteration": it, "start": start, "criterion": value}
    row.update({f"criterion_{m}": float(c) for m, c in zip(motions, per_motion)})
    row.update({n: float(v) for n, v in zip(names.PARAM_NAMES, theta)})
    row.update({"grad_norm": grad_norm, "learning_rate": lr, "accepted": bool(ok),
                "wall_s": wall})
    return row

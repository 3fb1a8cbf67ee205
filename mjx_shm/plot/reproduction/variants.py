"""The models `mjx-shm reproduce` simulates (`VARIANTS`), the sets the thesis compares, and
their simulation jobs with the MuJoCo C backend in worker processes (`plan_jobs`, `run_jobs`)."""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable, Sequence

import numpy as np

from mjx_shm import xla
from mjx_shm.model import builder, names, params as params_lib
from mjx_shm.plot.reproduction.spectra import segment_seconds, spectrum_from_records
from mjx_shm.simulate.physics.signal import random_vibration

# --- Variants ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variant:
    """One model the thesis compares: a parameter set, builder options and a time step.

    Attributes:
      name: key (file names, tables).
      label: legend text.
      params: bundled parameter set (`mjx_shm.model.params.SETS`).
      model: keyword options of `builder.load_model`, as sorted (key, value) pairs.
      timestep: physics step (s).
      motions: seat motions simulated (default all three).
      source: where the thesis uses it.
      full_only: simulated only in the full (not --quick) run.
    """

    name: str
    label: str
    params: str = "thesis_grid"
    model: tuple = ()
    timestep: float = 1e-3
    motions: tuple = names.MOTIONS
    source: str = ""
    full_only: bool = False

    @property
    def model_kwargs(self) -> dict:
        return dict(self.model)


VARIANTS: tuple[Variant, ...] = (
    Variant("default", "SHM (two-block backrest)",
            source="Sec 4.4/5 final model: two-block backrest with friction, waist slide, 1 ms"),
    Variant("no_friction", "no backrest friction", model=(("backrest_friction", False),),
            source="Sec 4.2.1"),
    Variant("single", "single backrest", model=(("backrest", "single"),),
            source="Sec 4.2.3 original backrest; the 'old geometry' of Sec 6.4"),
    Variant("dt_0.5ms", "Ts = 0.5 ms", timestep=5e-4, source="Secs 4.2.2, 5"),
    Variant("no_waist", "no-waist", model=(("waist_translation", False),), source="Sec 6.4"),
    Variant("printed_masses", "printed masses", model=(("masses", "printed"),),
            source="Table 2-2 as printed (no thesis comparison)"),
    Variant("thesis_initial", "thesis_initial", params="thesis_initial",
            source="Table 4-1 initial values (no thesis figure)"),
    Variant("dt_0.2ms", "Ts = 0.2 ms", timestep=2e-4, source="Secs 5, 6.3", full_only=True),
    Variant("dt_0.1ms", "Ts = 0.1 ms", timestep=1e-4, motions=("lateral",),
            source="Sec 6.3 (lateral only, Figs 6.2-6.3)", full_only=True),
)
VARIANT_BY_NAME = {v.name: v for v in VARIANTS}
QUICK_VARIANTS = ("default", "no_friction", "single", "no_waist")

# Sets compared by the thesis.
SEC43 = ("default", "no_friction", "dt_0.5ms", "single")   # Figs 4.4-4.6
SEC64 = ("default", "single", "no_waist")                   # Figs 6.4-6.6
TIMESTEPS = ("default", "dt_0.5ms", "dt_0.2ms")             # Figs 5.1-5.6

# Dofs of the thesis's figures per motion (Figs 4.4-4.6: fore-aft x, pitch; lateral y, roll,
# yaw; vertical x, z, pitch).
FIGURE_DOFS = {"fore_aft": ("x", "pitch"), "lateral": ("y", "roll", "yaw"),
               "vertical": ("x", "z", "pitch")}
FIGURE_GROUPS: dict[str, tuple[str, tuple[str, ...]]] = {
    "factors": ("Sec 4.3 (Figs 4.4-4.6): backrest friction, time step, backrest shape", SEC43),
    "geometry": ("Sec 6.4 (Figs 6.4-6.6): backrest geometry and the no-waist model", SEC64),
    "timestep": ("Secs 5, 6.3 (Figs 5.1-5.6, 6.2-6.3): time step",
                 ("default", "dt_0.5ms", "dt_0.2ms", "dt_0.1ms")),
    "parameters": ("masses and parameter sets (no thesis figure)",
                   ("default", "printed_masses", "thesis_initial")),
}
BACKREST_SETS = ("thesis_grid", "thesis_initial")


def variant_label(v: str) -> str:
    """The legend text of variant `v` (`v` itself if unknown)."""
    return VARIANT_BY_NAME[v].label if v in VARIANT_BY_NAME else v


# --- Simulation (worker processes) ---------------------------------------------------------

_SIMS: dict = {}     # per worker process: (model options, timestep) -> CSimulator


def _worker_init() -> None:
    # One thread per process: two processes share the two cores.
    xla.add_flags("--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def _simulator(model_kwargs: dict, timestep: float):
    # in the worker, after `_worker_init`: JAX reads JAX_PLATFORMS when it is first imported
    from mjx_shm.simulate.engines.mujoco_c import CSimulator
    from mjx_shm.simulate.engines.rollout import SimConfig

    key = (tuple(sorted(model_kwargs.items())), timestep)
    if key not in _SIMS:
        cfg = SimConfig(timestep=timestep, sample_rate=100)
        _SIMS[key] = CSimulator(cfg, model=builder.load_model(**model_kwargs))
    return _SIMS[key]


def run_job(job: dict) -> dict:
    """One simulation (runs in a worker). job: kind "response" (variant, motion, duration,
    seed) or "backrest" (params, motion, duration, seed, every)."""
    t0 = time.perf_counter()
    variant = VARIANT_BY_NAME[job["variant"]]
    sim = _simulator(variant.model_kwargs, variant.timestep)
    theta = params_lib.get_set(job.get("params", variant.params)).to_array()
    axis = names.motion_axis_letter(job["motion"])
    sig = random_vibration(duration=job["duration"], dt=variant.timestep, axis=axis,
                           seed=job["seed"])
    out = dict(job)
    if job["kind"] == "response":
        r = sim.simulate(theta, sig)
        fs = 1.0 / (r.time[1] - r.time[0])
        out["spectrum"] = spectrum_from_records(
            r.platform, r.segments[0], fs, segment_seconds(job["duration"]),
            diverged=bool(r.diverged[0]))
        out["settle_time"] = float(r.settle_time[0])
    else:
        out.update(_backrest_run(sim, theta, sig, job["every"]))
    out["elapsed"] = time.perf_counter() - t0
    return out


def _backrest_run(sim, theta, sig, every: int) -> dict:
    """Backrest normal forces after settling and, every `every` steps of the shaking, the
    forces the contact law applied in that step."""
    pairs = [p[0] for p in names.CONTACT_PAIRS]
    back = [pairs.index("C2_lower"), pairs.index("C2_upper")]
    m, d, z, t_settle = sim.settle(theta)
    k, c = (np.asarray(x, dtype=float) for x in params_lib.contact_coefficients(
        np.asarray(theta, dtype=float), sim.fixed))
    settled = sim.contact_state(m, d, z, k, c)["normal_force"]
    axis = np.zeros(3)
    axis["xyz".index(sig.axis)] = 1.0
    forces = []
    for s in range(sig.n_samples):
        px, pv = sig.displacement[s] * axis, sig.velocity[s] * axis
        z_before = z
        z = sim.step(m, d, z, k, c, px, pv)
        if not np.all(np.isfinite(d.qpos)):
            return dict(settled_force=settled[back], settle_time=t_settle, forces=None)
        if s % every == 0:
            # d still holds this step's kinematics (mj_step1): the force that was applied.
            forces.append(sim.contact_state(m, d, z_before, k, c, px, pv)["normal_force"][back])
    return dict(settled_force=np.asarray(settled)[back], settle_time=t_settle,
                forces=np.asarray(forces))


def run_jobs(jobs: Sequence[dict], workers: int = 2, progress: Callable | None = None) -> list:
    """Runs jobs in `workers` processes (forkserver, else spawn); returns their outputs in
    the jobs' order. workers <= 1 runs them here."""
    if workers <= 1:
        _worker_init()
        return [run_job(j) for j in jobs]
    import concurrent.futures as cf
    import multiprocessing as mp

    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    order = sorted(range(len(jobs)), key=lambda i: -_cost(jobs[i]))   # longest first
    results: list = [None] * len(jobs)
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method),
                                initializer=_worker_init) as pool:
        futures = {pool.submit(run_job, jobs[i]): i for i in order}
        for fut in cf.as_completed(futures):
            results[futures[fut]] = fut.result()
            if progress:
                progress(results[futures[fut]])
    return results


def _cost(job: dict) -> float:
    return job["duration"] / VARIANT_BY_NAME[job["variant"]].timestep


def plan_jobs(variants: Sequence[str], motions: Sequence[str], duration: float,
              backrest: bool = True, seed: int = 0, every: int = 10) -> list[dict]:
    """Response jobs for every variant x motion it runs, and backrest-load runs (each of
    `motions`, default model) at `BACKREST_SETS`."""
    jobs = [dict(kind="response", variant=v, motion=mo, duration=duration, seed=seed)
            for v in variants for mo in motions if mo in VARIANT_BY_NAME[v].motions]
    if backrest:
        jobs += [dict(kind="backrest", variant="default", params=p, motion=mo,
                      duration=duration, seed=seed, every=every)
                 for p in BACKREST_SETS for mo in motions]
    return jobs

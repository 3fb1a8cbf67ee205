"""Do gradients work through the MJX seat-vibration simulation? Measurements for issue 7.

Plain Python, three parts (results feed bench/GRADIENTS.md):

  python bench/gradients.py timings   --out bench/out   # (b) forward vs reverse mode
  python bench/gradients.py roughness --out bench/out   # (a) Fig 3.1 roughness -> roughness.png
  python bench/gradients.py compare   --out bench/out   # (c) grid / grid+refine / refine

Everything runs in float64. `timings` runs each variant in its own process (fresh memory);
memory is XLA's temp buffer size of the compiled program plus the peak resident-memory growth
while it runs (sampled every 5 ms).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mjx_shm.model import names, params  # noqa: E402
from mjx_shm.search import refine  # noqa: E402
from mjx_shm.search import bounds as bounds_lib  # noqa: E402
from mjx_shm.search import objective as objective_lib  # noqa: E402
from mjx_shm.search import settings as refine_settings  # noqa: E402
from mjx_shm.simulate.settings import SimSettings  # noqa: E402

HERE = Path(__file__).resolve().parent
TRUTH_C = dict(Sp=88000.0, Ds=1150.0, Sto=52000.0, Dsb=1100.0, Swx=3200.0, Dwx=35.0)


def machine() -> dict:
    return {"device": "2-core CPU developer machine" if os.cpu_count() == 2 else
            f"{os.cpu_count()}-core CPU", "jax": jax.__version__, "backend": jax.default_backend(),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}


# --- (b) timings ----------------------------------------------------------------------------

class _RssPeak:
    """Peak resident memory (bytes) above the level at start, sampled from /proc."""

    def __enter__(self):
        self.base = self.peak = _rss()
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop:
            self.peak = max(self.peak, _rss())
            time.sleep(0.005)

    def __exit__(self, *exc):
        self._stop = True
        self._t.join()

    @property
    def growth(self) -> int:
        return self.peak - self.base


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _objective(duration, settle_time, motions, chunk, free, noise=0.0):
    s = SimSettings(duration=duration, settle_time=settle_time, backend="mjx")
    truth = params.get_set("thesis_grid").to_array()
    ref = objective_lib.synthetic_reference(s, truth, motions, noise=noise)
    obj = objective_lib.Objective(s, ref, motions=motions, remat_chunk=chunk)
    return obj, bounds_lib.Bounds.from_table(free), truth


def one_variant(variant: str, chunk, duration: float, settle_time: float, free,
                motions=("vertical",)) -> dict:
    """Compile and run one derivative variant; returns its timings and gradient.

    Variants: "primal" (criterion only); "mono_<mode>" (`objective_lib.value_and_grad`: the whole
    chain as one jitted program, modes reverse / forward / forward_vmap); "staged_<mode>"
    (`objective_lib.make_value_and_grad`: settle, excite and criterion compiled separately).
    """
    obj, bounds, truth = _objective(duration, settle_time, motions, chunk, free)
    base = jnp.asarray(truth)
    z = jnp.asarray(bounds.to_z(truth[bounds.index])) + 0.2       # off the optimum

    def loss(z):
        c = obj.criteria(bounds.embed(z, base))
        return jnp.sum(c), c

    t0 = time.perf_counter()
    temp = None
    if variant == "primal":
        comp = jax.jit(loss).lower(z).compile()
        temp = comp.memory_analysis().temp_size_in_bytes
        run = comp
    elif variant == "mono_forward":     # Python loop over one jitted single-tangent jvp
        comp = jax.jit(lambda z, t: jax.jvp(loss, (z,), (t,))).lower(z, z).compile()
        temp = comp.memory_analysis().temp_size_in_bytes
        eye = jnp.eye(z.size)

        def run(z):
            outs = [comp(z, t) for t in eye]
            return outs[0][0], jnp.stack([o[1][0] for o in outs])
    elif variant.startswith("mono_"):
        comp = objective_lib.value_and_grad(loss, variant[5:]).lower(z).compile()
        temp = comp.memory_analysis().temp_size_in_bytes
        run = comp
    else:                               # staged: compiled on the first call
        run = objective_lib.make_value_and_grad(obj, bounds, base, variant[7:])
    first = time.perf_counter()
    jax.block_until_ready(run(z))
    t_first = time.perf_counter() - first
    times = []
    with _RssPeak() as mem:
        for _ in range(2):
            t = time.perf_counter()
            out = jax.block_until_ready(run(z))
            times.append(time.perf_counter() - t)
    t_run = min(times)
    t_compile = (first - t0) + (t_first - t_run)       # lowering+compile (+ first-call extra)
    if variant == "primal":
        value, grad = float(out[0]), None
    else:
        (value, _), g = out
        value, grad = float(value), np.asarray(g).tolist()
    steps = int(round(settle_time / 1e-3)) + len(motions) * int(round(duration / 1e-3))
    return {"variant": variant, "remat_chunk": chunk, "duration_s": duration,
            "settle_s": settle_time, "motions": list(motions), "n_params": len(free),
            "steps": steps, "compile_s": t_compile, "run_s": t_run,
            "ms_per_step": t_run / steps * 1e3,
            "xla_temp_mb": None if temp is None else temp / 1e6,
            "rss_growth_mb": mem.growth / 1e6,
            "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3,
            "value": value, "grad": grad}


TIMING_VARIANTS = [("staged_reverse", 1, "vertical"), ("staged_forward", None, "vertical"),
                   ("primal", None, "vertical"), ("mono_reverse", None, "vertical"),
                   ("mono_reverse", 1, "vertical"), ("mono_reverse", 50, "vertical"),
                   ("mono_forward", None, "vertical"), ("mono_forward_vmap", None, "vertical"),
                   ("staged_reverse", 1, "fore_aft,lateral,vertical")]


def timings(out: Path, duration: float, settle_time: float, free) -> list[dict]:
    rows = []
    path = out / "timings.json"
    for variant, chunk, motions in TIMING_VARIANTS:
        cmd = [sys.executable, __file__, "_variant", variant, str(chunk), str(duration),
               str(settle_time), ",".join(free), motions]
        res = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
        if res.returncode or not line:
            rows.append({"variant": variant, "remat_chunk": chunk, "error": res.stderr[-2000:]})
        else:
            rows.append(json.loads(line[-1]))
        print(json.dumps(rows[-1]), flush=True)
        path.write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))
    return rows


# --- (a) roughness ----------------------------------------------------------------------------

ROUGH_PARAMS = (("Sp", "vertical"), ("Swy", "fore_aft"), ("Swx", "lateral"))
_STEPS = np.array([1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1])
REL = np.concatenate([-_STEPS[::-1], [0.0], _STEPS])


def roughness(out: Path, duration: float, settle_time: float, with_tangent: bool = True):
    """Criteria (original and new) of thesis_initial with one parameter scaled by 1 + rel.

    Two settling variants, both MJX (unbatched jit), same signal and reference:
      "frozen": the rollout's settle (a body is frozen once every |qvel| < 1e-3, as the grid
        search runs it);
      "fixed": the refinement's fixed-length settle.
    Plus the MJX forward-mode derivative of the fixed variant at rel = 0 (the tangent).
    """
    from mjx_shm.criterion import criteria, reference as reference_lib
    from mjx_shm.search.evaluate import BAND, synthesize_table, welch_for
    from mjx_shm.simulate.engines import rollout

    settings = SimSettings(duration=duration, settle_time=settle_time, backend="mjx")
    # Reference: the sweeps' synthetic one (thesis_grid gains + 5 % noise, MuJoCo C, frozen
    # settle); base point: the thesis's gradient-search start (thesis_initial, Table 3-4).
    df, _ = synthesize_table(params.get_set("thesis_grid").to_array(),
                             dataclasses.replace(settings, backend="mujoco"), 0, 0.05,
                             "thesis_grid")
    ref = reference_lib.Reference(table=reference_lib.validate_reference(df), synthetic=True)
    base = params.get_set("thesis_initial").to_array()
    objs = {c: objective_lib.Objective(settings, ref, criterion=c) for c in ("new", "original")}
    fixed = objs["new"]                       # its compiled stages serve both criteria
    freqs = fixed.freqs
    frozen_sim = rollout.Simulator(settings.sim_config())
    frozen_settle = jax.jit(frozen_sim._settle_one)
    frozen_excite = jax.jit(frozen_sim._excite_one)
    welch = welch_for(settings)

    def gains(theta, motion, mode):
        th = jnp.asarray(theta)
        sig = tuple(jnp.asarray(x) for x in fixed._inputs[motion]["signal"])
        if mode == "fixed":
            g, div = fixed._jit("gains")(th, fixed._jit("settle")(th), sig)
        else:
            with jax.numpy_rank_promotion("allow"):
                d, _ = frozen_settle(th)
                segs, plat, div = frozen_excite(th, d, *sig)
            from mjx_shm.response import spectra
            g = spectra.gains_for_responses(plat, segs[None], welch).gain[0]
        return np.asarray(g), bool(div)

    rows = []
    t0 = time.perf_counter()
    for name, motion in ROUGH_PARAMS:
        refg = reference_lib.reference_arrays(ref, motion, freqs, band=BAND)
        for mode in ("frozen", "fixed"):
            for r in REL:
                th = base.copy()
                th[names.PARAM_INDEX[name]] *= 1.0 + r
                g, div = gains(th, motion, mode)
                row = {"param": name, "motion": motion, "settle": mode, "rel": float(r),
                       "diverged": div}
                for crit in ("original", "new"):
                    row[crit] = float(criteria.get_criterion(crit)(g[None], refg, freqs, motion,
                                                                  band=BAND)[0])
                rows.append(row)
            print(name, mode, "done", f"{time.perf_counter() - t0:.0f} s", flush=True)
    t_sims = time.perf_counter() - t0
    tangents = {}
    if with_tangent:
        for name, motion in ROUGH_PARAMS:
            i = names.PARAM_INDEX[name]
            t = time.perf_counter()
            th = jnp.asarray(base)
            tan = jnp.zeros(32).at[i].set(base[i])             # d theta / d rel
            settled, d_settled = fixed._jit("settle_jvp")(th, tan)
            sig = tuple(jnp.asarray(x) for x in fixed._inputs[motion]["signal"])
            (g, _), (dg, _) = fixed._jit("gains_jvp")(th, settled, sig, tan, d_settled)
            for crit, obj in objs.items():
                c, ct = obj._jit(f"criterion/{motion}")(g)
                tangents[f"{crit}/{name}"] = {"value": float(c),
                                              "slope": float(jnp.vdot(ct, dg)),
                                              "wall_s": time.perf_counter() - t}
                print("tangent", crit, name, tangents[f"{crit}/{name}"], flush=True)
    doc = {"machine": machine(), "duration_s": duration, "settle_s": settle_time,
           "sim_wall_s": t_sims, "n_sims": len(rows), "rows": rows, "tangents": tangents}
    (out / "roughness.json").write_text(json.dumps(doc, indent=1))
    plot_roughness(doc, out / "roughness.png")
    return doc


def plot_roughness(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.DataFrame(doc["rows"])
    tangents = doc.get("tangents", {})
    rows = 3 if tangents else 2
    fig, axes = plt.subplots(rows, len(ROUGH_PARAMS), figsize=(4.2 * len(ROUGH_PARAMS),
                                                               3.5 * rows), squeeze=False)
    for j, (name, motion) in enumerate(ROUGH_PARAMS):
        for i, crit in enumerate(("original", "new")):
            ax = axes[i, j]
            for mode, style in (("frozen", "o-"), ("fixed", "s--")):
                d = df[(df.param == name) & (df.settle == mode)].sort_values("rel")
                c0 = float(d.loc[d.rel == 0, crit].iloc[0])
                ax.plot(d.rel, d[crit] - c0, style, ms=3, lw=1,
                        label=f"settle {mode}" + (" (grid search)" if mode == "frozen" else
                                                  " (refine)"))
            tan = doc.get("tangents", {}).get(f"{crit}/{name}")
            if tan:
                x = np.linspace(-0.1, 0.1, 201)
                ax.plot(x, tan["slope"] * x, "k:", lw=1, label="MJX gradient (tangent)")
            ax.set_xscale("symlog", linthresh=1e-4)
            ax.set_title(f"{name} ({motion}), {crit} criterion", fontsize=9)
            ax.set_xlabel("relative change of the parameter")
            ax.set_ylabel("criterion - criterion at thesis_initial")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        if tangents:         # difference quotient over the exact slope: 1 where smooth
            ax = axes[2, j]
            d = df[(df.param == name) & (df.settle == "fixed")].sort_values("rel")
            for crit, style in (("original", "o-"), ("new", "s--")):
                slope = tangents[f"{crit}/{name}"]["slope"]
                c0 = float(d.loc[d.rel == 0, crit].iloc[0])
                for sign, fill in ((1, "full"), (-1, "none")):
                    e = d[np.sign(d.rel) == sign]
                    ax.plot(np.abs(e.rel), (e[crit] - c0) / e.rel / slope, style, ms=4, lw=1,
                            fillstyle=fill, label=f"{crit}, {'+' if sign > 0 else '-'} change")
            ax.axhline(1.0, color="k", lw=0.8, ls=":")
            ax.set_xscale("log")
            ax.set_xlabel("|relative change|")
            ax.set_ylabel("difference quotient / MJX derivative")
            ax.set_title(f"{name}: finite differences against the exact derivative", fontsize=9)
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7)
    fig.suptitle(f"Criterion against small parameter changes (cf. thesis Fig 3.1); "
                 f"{doc['duration_s']:g} s records, SYNTHETIC reference", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


# --- (c) comparison on a synthetic reference with known parameters --------------------------

def compare(out: Path, duration: float, settle_time: float, iterations: int, lr: float,
            base: str = "thesis_initial"):
    """Grid search alone, grid then refinement, refinement alone (from thesis_initial).

    The SYNTHETIC truth is the parameter set `base` with the six free parameters set to
    TRUTH_C. base = thesis_initial: only the six free parameters are wrong at the start, so
    the criterion's minimum (0) is reachable and the parameter error measures recovery.
    base = thesis_grid: the 26 fixed parameters are wrong too (thesis_initial differs from
    thesis_grid in 19 of the 26), a misfit the free parameters cannot remove.
    """
    from mjx_shm.search import grid, loop
    from mjx_shm.search.evaluate import SimEvaluator

    truth = params.get_set(base).to_array()
    for n, v in TRUTH_C.items():
        truth[names.PARAM_INDEX[n]] = v
    free = tuple(TRUTH_C)
    settings = SimSettings(duration=duration, settle_time=settle_time, backend="mujoco",
                           chunk_size=16)
    ref = objective_lib.synthetic_reference(settings, truth)          # noise-free: optimum is 0
    start = params.get_set("thesis_initial").to_array()
    # The grid search with the same criterion function as refinement (fixed-length settle),
    # on the MuJoCo C backend (fast on CPU): the demo's three pairs and 3x3 grids.
    ev = SimEvaluator(settings, ref, criterion="new")
    ev.sim.config = dataclasses.replace(ev.sim.config, settle_tol=0.0)
    ax = grid.Axis.from_values
    pairs = (grid.PairGrid("vertical", ax("Sp", [80000, 90000, 100000]), ax("Ds", [0, 750, 1500])),
             grid.PairGrid("fore_aft", ax("Sto", [20000, 40000, 60000]), ax("Dsb", [0, 800, 1600])),
             grid.PairGrid("lateral", ax("Swx", [500, 2000, 10000]), ax("Dwx", [0, 10, 20])))
    obj = objective_lib.Objective(dataclasses.replace(settings, backend="mjx"), ref)
    bounds = bounds_lib.Bounds.from_table(free)
    total = jax.jit(obj.criteria)
    rs = refine_settings.RefineSettings(params=free, iterations=iterations, learning_rate=lr)
    rows = []

    def record(label, theta, n_sims, wall, extra=None):
        c = np.asarray(total(jnp.asarray(theta)))
        err = {n: float(theta[names.PARAM_INDEX[n]] / truth[names.PARAM_INDEX[n]] - 1.0)
               for n in free}
        row = {"strategy": label, "criterion": float(c.sum()),
               **{f"criterion_{m}": float(x) for m, x in zip(obj.motions, c)},
               "max_abs_rel_error": max(abs(e) for e in err.values()),
               "rel_error": err, "simulations": n_sims, "wall_s": wall, **(extra or {})}
        rows.append(row)
        print(json.dumps(row), flush=True)
        doc = {"machine": machine(), "truth_base": base, "truth": TRUTH_C,
               "duration_s": duration, "settle_s": settle_time, "iterations": iterations,
               "learning_rate": lr, "rows": rows}
        (out / f"compare_{base}.json").write_text(json.dumps(doc, indent=1))

    record("start (thesis_initial)", start, 0, 0.0)
    t = time.perf_counter()
    res = loop.search(ev, start, pairs, loop.SearchSettings(max_passes=2, rel_tol=None),
                      progress=False)
    t_grid = time.perf_counter() - t
    ev.sim.close()
    record("grid search", res.theta, res.n_evaluated, t_grid)
    vg = objective_lib.make_value_and_grad(obj, bounds, jnp.asarray(res.theta), "reverse")
    r1 = refine.refine(obj, res.theta, rs, out=out / f"grid_then_refine_{base}", vg=vg)
    # simulations: one settle + one excitation per motion per evaluation (each with gradient)
    record("grid search + refinement", r1.theta, res.n_evaluated + r1.n_evaluations * 3,
           t_grid + r1.wall_s, {"refine_evaluations": r1.n_evaluations})
    vg0 = objective_lib.make_value_and_grad(obj, bounds, jnp.asarray(start), "reverse")
    r2 = refine.refine(obj, start, rs, out=out / f"refine_only_{base}", vg=vg0)
    record("refinement alone (from thesis_initial)", r2.theta, r2.n_evaluations * 3, r2.wall_s,
           {"refine_evaluations": r2.n_evaluations})
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("what", choices=("timings", "roughness", "compare", "plot", "_variant"))
    p.add_argument("rest", nargs="*")
    p.add_argument("--out", default=str(HERE / "out"))
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--settle", type=float, default=None)
    p.add_argument("--params", default="Sp,Ds,Swy")
    p.add_argument("--iterations", type=int, default=15)
    p.add_argument("--lr", type=float, default=refine_settings.LEARNING_RATE)
    p.add_argument("--no-tangent", action="store_true")
    p.add_argument("--base", default="thesis_initial",
                   help="compare: the set the SYNTHETIC truth is built on")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.what == "_variant":
        variant, chunk, duration, settle, free, motions = a.rest
        row = one_variant(variant, None if chunk == "None" else int(chunk), float(duration),
                          float(settle), free.split(","), tuple(motions.split(",")))
        print(json.dumps(row))
    elif a.what == "timings":
        timings(out, a.duration or 2.0, a.settle or 0.5, a.params.split(","))
    elif a.what == "roughness":
        roughness(out, a.duration or 40.0, a.settle or 3.0, not a.no_tangent)
    elif a.what == "plot":
        plot_roughness(json.loads((out / "roughness.json").read_text()), out / "roughness.png")
    else:
        compare(out, a.duration or 3.0, a.settle or 1.0, a.iterations, a.lr, a.base)


if __name__ == "__main__":
    main()

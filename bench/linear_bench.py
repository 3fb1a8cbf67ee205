"""The linearised model's evaluator (response/linear.py, search/linear.py): speed, agreement
with the simulated gains, and the linear criterion as a screen of grids.

Subcommands (each writes DIR/linear_<name>.json and prints markdown tables):

- `speed`: parameter sets per second for all three motions (settling, the exact Jacobians of
  the step by dual numbers, the modal frequency response) on random Table 3-5 grid sets,
  wall and CPU time, beside the native backend simulating the same sets' 40 s records;
- `agreement`: thesis_grid and random grid sets (Table 3-5 nodes, every parameter drawn),
  each shaken for 40 s at 0.3 m/s^2 rms with `--seeds` excitation seeds and once at
  0.03 m/s^2: per motion and required channel, the median over the criterion band of
  |G_time / G_linear - 1| against the seed-to-seed median |G_seed_a / G_seed_b - 1|, and the
  difference split in two: the Welch estimate of the state-space model's own simulated
  response against its exact H (the estimator: leakage, transients), and the model's against
  that estimate (the nonlinearity);
- `slip`: friction use |F_t| / (mu F_n) of each contact at rest and the share of recorded
  samples at the Coulomb cap, thesis_grid, each motion at 0.3 and 0.03 m/s^2 (MuJoCo C);
- `screen`: one pass of sweeps/thesis.yaml's pair-wise search (its SYNTHETIC reference, the
  time-domain criterion choosing), each grid also ranked by the linear criterion: the linear
  rank of the time-domain best node and of the time-domain top 3, per grid and motion.

The CLI runs with one OpenBLAS thread unless OPENBLAS_NUM_THREADS says otherwise (mjx_shm/cli.py);
this script does not set it: run it with OPENBLAS_NUM_THREADS=1 to measure what a sweep gets.

Usage: python bench/linear_bench.py speed|agreement|screen|slip --out DIR [--sets 128]
       [--random 16] [--seeds 4] [--threads 2] [--motions vertical,fore_aft,lateral]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np
import scipy.signal

from mjx_shm.model import names, params
from mjx_shm.plot import reproduce
from mjx_shm.response import linear, spectra
from mjx_shm.search import evaluate, loop
from mjx_shm.search import linear as linear_search
from mjx_shm.search.settings import BAND
from mjx_shm.simulate.engines import native
from mjx_shm.simulate.engines.rollout import signal_record
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.sweep.config import load_config


def machine() -> dict:
    """`reproduce.machine_info` (CPU, versions, commit of the physics) with the load average
    and the OpenBLAS thread setting: the machine is shared."""
    return reproduce.machine_info() | {
        "load_avg_1min": os.getloadavg()[0],
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default")}


def random_grid_sets(n: int, seed: int = 0) -> np.ndarray:
    """n parameter sets, each parameter a random node of its Table 3-5 grid."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, len(names.PARAM_NAMES)))
    for j, name in enumerate(names.PARAM_NAMES):
        out[:, j] = rng.choice(params.grid_values(name), size=n)
    return out


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


# ---- speed -------------------------------------------------------------------------------

def speed(args) -> dict:
    settings = SimSettings()
    freqs = evaluate.welch_for(settings).freqs()
    band = np.asarray(spectra.band_mask(freqs, *BAND))
    thetas = random_grid_sets(args.sets, seed=1)
    lin = linear.Linearizer(settings.sim_config(), threads=args.threads)
    lin.state_space(thetas[:2])                                    # library loaded
    rows = []
    for label, mask in (("criterion band (evaluate)", band), ("every bin (gains tables)", None)):
        before = machine()["load_avg_1min"]
        ss, w1, c1 = _timed(lambda: lin.state_space(thetas))
        _, w2, c2 = _timed(lambda: lin.gains(ss, freqs, names.MOTIONS, mask))
        rows.append({"bins": label, "sets": len(thetas), "state_space_s": w1, "gains_s": w2,
                     "wall_s": w1 + w2, "cpu_s": c1 + c2, "sets_per_s": len(thetas) / (w1 + w2),
                     "cpu_ms_per_set": 1e3 * (c1 + c2) / len(thetas),
                     "load_before": before, "load_after": machine()["load_avg_1min"]})
    lin.close()
    sim = native.NativeSimulator(settings.sim_config(), threads=args.threads)
    n_time = min(8, len(thetas))
    signals = [settings.signal(m) for m in names.MOTIONS]
    which = np.tile(np.arange(3), n_time)
    sim.simulate_rows(thetas[:1], signals[:1], [0])
    _, w, c = _timed(lambda: sim.simulate_rows(np.repeat(thetas[:n_time], 3, axis=0), signals,
                                               which))
    sim.close()
    rows.append({"bins": "native time domain, 3 x 40 s records", "sets": n_time,
                 "wall_s": w, "cpu_s": c, "sets_per_s": n_time / w,
                 "cpu_ms_per_set": 1e3 * c / n_time, "load_after": machine()["load_avg_1min"]})
    print(f"| method | sets | wall s | sets/s | CPU ms per set | load avg |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['bins']} | {r['sets']} | {r['wall_s']:.2f} | {r['sets_per_s']:.1f} | "
              f"{r['cpu_ms_per_set']:.1f} | {r.get('load_before', r['load_after']):.1f} |")
    return {"rows": rows, "threads": args.threads}


# ---- agreement ----------------------------------------------------------------------------

def _time_gains(sim, settings_list, thetas, welch, rms=None):
    """{(set, motion, seed): (3, 6, F) gains} of records of every set and motion per
    settings (seed); rms: scale the signals to this rms (m/s^2)."""
    out = {}
    for k, st in enumerate(settings_list):
        signals = []
        for m in names.MOTIONS:
            sig = st.signal(m)
            if rms is not None:
                f = rms / 0.3
                sig = dataclasses.replace(sig, acceleration=f * sig.acceleration,
                                          velocity=f * sig.velocity,
                                          displacement=f * sig.displacement)
            signals.append(sig)
        which = np.tile(np.arange(3), len(thetas))
        segs, div, _ = sim.simulate_rows(np.repeat(thetas, 3, axis=0), signals, which)
        for r in range(len(thetas)):
            for j, m in enumerate(names.MOTIONS):
                i = 3 * r + j
                _, plat = signal_record(signals[j], sim.config.substeps)
                g = spectra.gains_for_responses(plat, segs[i:i + 1], welch)
                out[(r, m, k)] = None if div[i] else np.asarray(g.gain)[0]
    return out


def _linear_model_gains(ss, settings, welch, substeps):
    """{(set, motion): (3, 6, F)} Welch gains of the state-space model itself driven by
    `settings`' signals (`scipy.signal.dlsim` from rest): what the estimator makes of an
    exactly linear model, transients and leakage included."""
    out = {}
    for m in names.MOTIONS:
        sig = settings.signal(m)
        axis = names.MOTION_AXIS[m]
        u = np.stack([np.asarray(sig.displacement), np.asarray(sig.velocity)], axis=1)
        _, plat = signal_record(sig, substeps)
        for r in range(ss.n_sets):
            b = np.stack([ss.b_disp[r][:, axis], ss.b_vel[r][:, axis]], axis=1)
            _, y, _ = scipy.signal.dlsim((ss.a[r], b, ss.c[r], np.zeros((18, 2)), ss.dt), u)
            y = y[substeps - 1::substeps][:len(plat)].reshape(1, -1, 3, 6)
            out[(r, m)] = np.asarray(spectra.gains_for_responses(plat, y, welch).gain)[0]
    return out


def agreement(args) -> dict:
    settings = SimSettings()
    welch = evaluate.welch_for(settings)
    freqs = welch.freqs()
    band = np.asarray(spectra.band_mask(freqs, *BAND))
    thetas = np.vstack([params.get_set("thesis_grid").to_array()[None],
                        random_grid_sets(args.random, seed=2)])
    labels = ["thesis_grid"] + [f"random {i}" for i in range(args.random)]
    lin = linear.Linearizer(settings.sim_config(), threads=args.threads)
    ss = lin.state_space(thetas)
    growth = ss.growth_rate() * settings.duration
    lin_g = linear.gains(ss, freqs)
    seeds = [dataclasses.replace(settings, signal_seed=s) for s in range(args.seeds)]
    t = _time_gains(lin.native, seeds, thetas, welch)
    small = _time_gains(lin.native, seeds[:1], thetas, welch, rms=0.03)
    lin.close()
    lin_sim = _linear_model_gains(ss, settings, welch, settings.sim_config().substeps)
    rows = []
    for r, label in enumerate(labels):
        for m in names.MOTIONS:
            for s_i, seg in enumerate(names.RESPONSE_SEGMENTS):
                for dof in names.REQUIRED_DOFS[m]:
                    d = names.DOFS.index(dof)
                    g_lin = lin_g[m].gain[r, s_i, d, band]
                    runs = [t[(r, m, k)] for k in range(args.seeds)]
                    if any(x is None for x in runs) or not np.all(np.isfinite(g_lin)):
                        rows.append({"set": label, "motion": m, "segment": seg, "dof": dof,
                                     "diverged": True})
                        continue
                    g_t = np.stack([x[s_i, d, band] for x in runs])
                    lin_diff = float(np.mean([np.median(np.abs(g / g_lin - 1)) for g in g_t]))
                    pairs = [(a, b) for a in range(len(g_t)) for b in range(a + 1, len(g_t))]
                    noise = float(np.mean([np.median(np.abs(g_t[a] / g_t[b] - 1))
                                           for a, b in pairs]))
                    bias = float(np.median(np.abs(g_t.mean(axis=0) / g_lin - 1)))
                    s = small[(r, m, 0)]
                    small_diff = (None if s is None else
                                  float(np.median(np.abs(s[s_i, d, band] / g_lin - 1))))
                    g_ls = lin_sim[(r, m)][s_i, d, band]
                    estimator = float(np.median(np.abs(g_ls / g_lin - 1)))
                    nonlinearity = float(np.median(np.abs(g_t[0] / g_ls - 1)))
                    rows.append({"set": label, "motion": m, "segment": seg, "dof": dof,
                                 "diverged": False, "linear_diff": lin_diff,
                                 "estimator": estimator, "nonlinearity": nonlinearity,
                                 "seed_noise": noise, "bias_of_mean": bias,
                                 "diff_003": small_diff, "growth_e_folds": float(growth[r])})
    _print_agreement(rows)
    return {"rows": rows, "seeds": args.seeds, "labels": labels}


def _print_agreement(rows):
    ok = [r for r in rows if not r["diverged"]]
    print("| motion | segment | dof | thesis_grid: linear vs time | seed-to-seed | "
          "random sets: linear vs time (median, max) | seed-to-seed (median) | "
          "sets within noise | 0.03 m/s^2: linear vs time (max over sets) | "
          "estimator on the linear model (median) | time vs linear model, same estimator "
          "(median) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for m in names.MOTIONS:
        for seg in names.RESPONSE_SEGMENTS:
            for dof in names.REQUIRED_DOFS[m]:
                sel = [r for r in ok if (r["motion"], r["segment"], r["dof"]) == (m, seg, dof)]
                tg = [r for r in sel if r["set"] == "thesis_grid"]
                rnd = [r for r in sel if r["set"] != "thesis_grid"]
                if not sel:
                    continue
                lin_r = [r["linear_diff"] for r in rnd]
                within = sum(r["linear_diff"] <= r["seed_noise"] for r in sel)
                small = [r["diff_003"] for r in sel if r["diff_003"] is not None]
                tg_txt = (f"{100 * tg[0]['linear_diff']:.2f} % | {100 * tg[0]['seed_noise']:.2f} %"
                          if tg else "diverged | -")
                print(f"| {m} | {seg} | {dof} | {tg_txt} | "
                      f"{100 * np.median(lin_r):.2f} %, {100 * np.max(lin_r):.2f} % | "
                      f"{100 * np.median([r['seed_noise'] for r in rnd]):.2f} % | "
                      f"{within} of {len(sel)} | {100 * max(small):.2f} % | "
                      f"{100 * np.median([r['estimator'] for r in sel]):.2f} % | "
                      f"{100 * np.median([r['nonlinearity'] for r in sel]):.2f} % |")
    print(f"\nsets with a diverged record or unstable linear model: "
          f"{sorted({r['set'] for r in rows if r['diverged']})}")


# ---- screen -------------------------------------------------------------------------------

class _Study(evaluate.SimEvaluator):
    """The time-domain evaluator that also ranks every grid request by the linear criterion
    and records where the time-domain best rows fall in that ranking."""

    def __init__(self, *a, linearizer=None, **k):
        super().__init__(*a, **k)
        self.linear = linear_search.LinearEvaluator(
            dataclasses.replace(self.settings, method="linear",
                                linear_motions=names.MOTIONS),
            self.reference, criterion=self.criterion_name, band=self.band, simulation=self.sim,
            linearizer=linearizer)
        self.records = []

    def evaluate_many(self, requests):
        out = super().evaluate_many(requests)
        for (m, t), res in zip(requests, out):
            if len(t) < 4:
                continue
            lin = self.linear.linear_criteria([(m, t)])[0].criterion
            order = np.argsort(lin, kind="stable")
            rank = np.empty(len(t), int)
            rank[order] = np.arange(1, len(t) + 1)
            best = np.argsort(res.criterion, kind="stable")[:3]
            self.records.append({"motion": m, "rows": len(t),
                                 "rank_of_best": int(rank[best[0]]),
                                 "ranks_of_top3": [int(rank[b]) for b in best],
                                 "time_best": float(res.criterion[best[0]]),
                                 "linear_of_time_best": float(lin[best[0]]),
                                 "linear_best": float(lin[order[0]])})
            print(f"  {m}: {len(t)} rows; time-domain best at linear rank {rank[best[0]]}, "
                  f"top 3 at {[int(rank[b]) for b in best]}", flush=True)
        return out


def screen(args) -> dict:
    config = load_config(args.sweep)
    motions = tuple(args.motions.split(","))
    pairs = tuple(g for g in config.pairs if g.motion in motions)
    settings = dataclasses.replace(config.simulation, backend="native", chunk_size=64)
    ref = evaluate.sweep_reference(config.reference, settings, Path(args.out))
    lin = linear.Linearizer(settings.sim_config(), threads=args.threads)
    ev = _Study(settings, ref, criterion=config.criterion.name, g_ref=config.criterion.g_ref,
                linearizer=lin)
    loop_settings = dataclasses.replace(config.loop, max_passes=1)
    t0 = time.perf_counter()
    loop.search(ev, config.start_theta(), pairs, loop_settings, progress=False)
    wall = time.perf_counter() - t0
    ev.close()
    lin.close()
    print("| motion | grids | rows per grid | linear rank of the time-domain best (each grid) "
          "| k holding the best of every grid | k holding the top 3 of every grid |")
    print("|---|---|---|---|---|---|")
    for m in motions:
        rec = [r for r in ev.records if r["motion"] == m]
        if not rec:
            continue
        print(f"| {m} | {len(rec)} | {', '.join(str(r['rows']) for r in rec)} | "
              f"{', '.join(str(r['rank_of_best']) for r in rec)} | "
              f"{max(r['rank_of_best'] for r in rec)} | "
              f"{max(max(r['ranks_of_top3']) for r in rec)} |")
    return {"records": ev.records, "wall_s": wall, "sweep": str(args.sweep)}


# ---- slip -------------------------------------------------------------------------------

def slip(args) -> dict:
    """Friction use |F_t| / (mu F_n) of the backrest (and every other) contact at the settled
    state and at every recorded sample of 40 s of each motion at 0.3 and 0.03 m/s^2 rms
    (MuJoCo C backend, thesis_grid): the share of samples at the Coulomb cap (slipping)."""
    import mujoco

    from mjx_shm.simulate.engines import mujoco_c
    from mjx_shm.simulate.physics import signal as signal_lib

    settings = SimSettings()
    csim = mujoco_c.CSimulator(settings.sim_config())
    theta = params.get_set("thesis_grid").to_array()
    k, c = (np.asarray(x, dtype=float) for x in params.contact_coefficients(theta))
    mu = csim.geom.friction

    def use(out):
        f, n = out["force"], out["normal"]
        ft = f - np.sum(f * n, axis=1, keepdims=True) * n
        return np.linalg.norm(ft, axis=1) / np.maximum(mu * out["normal_force"], 1e-30)

    rows = []
    for rms in (0.3, 0.03):
        for motion in names.MOTIONS:
            sig = settings.signal(motion)
            disp, vel = signal_lib.translation(sig)
            disp, vel = disp * rms / 0.3, vel * rms / 0.3
            m, d, z, _ = csim.settle(theta)
            rest = use(csim.contact_state(m, d, z, k, c))
            sub, uses = settings.sim_config().substeps, []
            for i in range(disp.shape[0] // sub):
                for j in range(sub):
                    z = csim.step(m, d, z, k, c, disp[i * sub + j], vel[i * sub + j])
                mujoco.mj_fwdPosition(m, d)
                mujoco.mj_fwdVelocity(m, d)
                s_last = i * sub + sub - 1
                uses.append(use(csim.contact_state(m, d, z, k, c, disp[s_last], vel[s_last])))
            uses = np.array(uses)
            row = {"rms": rms, "motion": motion}
            for p, pair in enumerate(csim.geom.names):
                row[pair] = {"at_rest": float(rest[p]),
                             "slipping_share": float(np.mean(uses[:, p] > 1 - 1e-6))}
            rows.append(row)
            shown = ("C2_lower", "C2_upper", "C1", "C5_r")
            print(f"{rms} {motion}: " + ", ".join(
                f"{p} rest {row[p]['at_rest']:.2f} slip {100 * row[p]['slipping_share']:.1f} %"
                for p in shown), flush=True)
    return {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("speed", "agreement", "screen", "slip"))
    ap.add_argument("--out", type=Path, default=Path("bench/out"))
    ap.add_argument("--sets", type=int, default=128)
    ap.add_argument("--random", type=int, default=16)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sweep", type=Path, default=Path("sweeps/thesis.yaml"))
    ap.add_argument("--motions", default="vertical,fore_aft,lateral")
    args = ap.parse_args()
    if jax.default_backend() == "cpu":           # as the CLI: float64 gains on a CPU
        jax.config.update("jax_enable_x64", True)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"speed": speed, "agreement": agreement, "screen": screen,
              "slip": slip}[args.what](args)
    result["machine"] = machine()
    (args.out / f"linear_{args.what}.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

"""Time-step study (thesis Sec 6.3): gains of thesis_grid at 1 ms, 0.5 ms and 0.2 ms.

For each seat motion the same 40 s random vibration (`signal.random_vibration`, a fixed seed per
motion, sampled at each time step) shakes the model, settled for up to 3 s, on the MuJoCo C
backend. Responses are recorded at 100 Hz and their gains estimated by Welch with 10 s segments
(`spectra.WelchConfig.default(fs=100)`). The required gains (`names.REQUIRED_DOFS`) of head,
trunk and pelvis at 1 ms and 0.5 ms are compared with those at 0.2 ms over 0.3-8 Hz.

Two relative differences, per motion, over the required channels (segment x dof) and the band's
bins:
  pointwise:  |G_dt - G_ref| / G_ref at each bin (max and rms);
  peak-norm:  |G_dt - G_ref| / max_band(G_ref) of the same channel (max and rms): a channel's
              error measured against its own size, which does not blow up at a notch where
              G_ref is close to zero.

Run:   .venv/bin/python bench/timestep_study.py [--workers 2] [--out bench/TIMESTEP.md]
Writes bench/TIMESTEP.md and prints it.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime
import multiprocessing
import platform
import time
from pathlib import Path

import numpy as np

MOTIONS = ("fore_aft", "lateral", "vertical")
SEEDS = {"fore_aft": 0, "lateral": 1, "vertical": 2}   # as search.evaluate (signal_seed 0)
TIMESTEPS = (1e-3, 5e-4, 2e-4)
REF_DT = 2e-4
DURATION, SETTLE, FS, BAND = 40.0, 3.0, 100.0, (0.3, 8.0)


def run_one(args):
    """Simulate thesis_grid in one motion at one time step; returns gains and timings."""
    motion, dt = args
    from mjx_shm.model import names, params
    from mjx_shm.response import spectra
    from mjx_shm.simulate.engines import mujoco_c, rollout
    from mjx_shm.simulate.physics import signal

    theta = params.get_set("thesis_grid").to_array()
    axis = names.motion_axis_letter(motion)
    sig = signal.random_vibration(duration=DURATION, dt=dt, seed=SEEDS[motion], axis=axis)
    sim = mujoco_c.CSimulator(rollout.SimConfig(timestep=dt, sample_rate=FS, settle_time=SETTLE))
    t0, c0 = time.perf_counter(), time.process_time()
    resp = sim.simulate(theta, sig)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    g = spectra.gains_for_responses(np.asarray(resp.platform), np.asarray(resp.segments),
                                    spectra.WelchConfig.default(fs=FS))
    settle = float(resp.settle_time[0])
    return dict(motion=motion, dt=dt, wall=wall, cpu=cpu, settle=settle,
                steps=int(round((DURATION + settle) / dt)), diverged=bool(resp.diverged[0]),
                freqs=np.asarray(g.freqs), gain=np.asarray(g.gain)[0])


def compare(run, ref, motion):
    """Relative differences of the required gains of `run` against `ref` over BAND."""
    from mjx_shm.model import names

    f = ref["freqs"]
    band = (f >= BAND[0] - 1e-9) & (f <= BAND[1] + 1e-9)
    dofs = [names.DOFS.index(d) for d in names.REQUIRED_DOFS[motion]]
    g = run["gain"][:, dofs][..., band]           # (3 segments, n_dofs, F)
    r = ref["gain"][:, dofs][..., band]
    diff = np.abs(g - r)
    point = diff / r
    peak = diff / np.max(r, axis=-1, keepdims=True)
    return dict(point_max=float(np.max(point)), point_rms=float(np.sqrt(np.mean(point ** 2))),
                peak_max=float(np.max(peak)), peak_rms=float(np.sqrt(np.mean(peak ** 2))),
                n_bins=int(band.sum()))


def worst_channel(run, ref, motion, peak=True):
    """(value, segment, dof, freq) of the largest peak-normalised (or pointwise) difference."""
    from mjx_shm.model import names

    f = ref["freqs"]
    band = (f >= BAND[0] - 1e-9) & (f <= BAND[1] + 1e-9)
    best = (0.0, "", "", 0.0)
    for s, seg in enumerate(names.RESPONSE_SEGMENTS):
        for dof in names.REQUIRED_DOFS[motion]:
            k = names.DOFS.index(dof)
            r = ref["gain"][s, k, band]
            e = np.abs(run["gain"][s, k, band] - r) / (np.max(r) if peak else r)
            i = int(np.argmax(e))
            if e[i] > best[0]:
                best = (float(e[i]), seg, dof, float(f[band][i]))
    return best


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).with_name("TIMESTEP.md")))
    args = ap.parse_args(argv)

    import mujoco

    jobs = [(m, dt) for dt in TIMESTEPS[::-1] for m in MOTIONS]   # longest runs first
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
        runs = {(r["motion"], r["dt"]): r for r in pool.map(run_one, jobs)}
    total = time.perf_counter() - t0

    lines = [
        "# Time-step study (thesis Sec 6.3)",
        "",
        f"- date: {datetime.date.today().isoformat()}",
        "- machine: 2-core CPU (developer machine), "
        f"{platform.processor() or platform.machine()}, {args.workers} worker processes",
        f"- mujoco {mujoco.__version__}, MuJoCo C backend (`mujoco_c.CSimulator`), float64",
        f"- parameters: thesis_grid; signal: `random_vibration(duration={DURATION:g}, dt=dt, "
        f"seed=<{', '.join(f'{m} {s}' for m, s in SEEDS.items())}>)`, 0.3 m/s^2 rms, 0.1-12 Hz",
        f"- settle up to {SETTLE:g} s; responses at {FS:g} Hz; Welch 10 s Hann, 50 % overlap "
        f"(0.1 Hz bins); band {BAND[0]}-{BAND[1]} Hz",
        "- compared: the required gains (`names.REQUIRED_DOFS`) of head, trunk, pelvis, against "
        f"dt = {REF_DT * 1e3:g} ms",
        "- pointwise: |G - G_ref| / G_ref per bin; peak-normalised: |G - G_ref| / max_band(G_ref) "
        "of the channel",
        f"- produced by `bench/timestep_study.py` (whole study {total:.0f} s wall)",
        "",
        "| motion | dt (ms) | pointwise max (where) | pointwise rms | peak-norm max (where) "
        "| peak-norm rms | wall per run (s) | CPU per run (s) | CPU ms per step | settled at (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    ratios = []
    for m in MOTIONS:
        ref = runs[(m, REF_DT)]
        for dt in TIMESTEPS:
            r = runs[(m, dt)]
            cost = (f"{r['wall']:.1f} | {r['cpu']:.1f} | {1e3 * r['cpu'] / r['steps']:.3f} | "
                    f"{r['settle']:.2f}")
            if r["diverged"]:
                lines.append(f"| {m} | {dt * 1e3:g} | diverged | | | | {cost} |")
                continue
            if dt == REF_DT:
                lines.append(f"| {m} | {dt * 1e3:g} | (reference) | | | | {cost} |")
                continue
            c = compare(r, ref, m)
            wp, wk = worst_channel(r, ref, m, peak=False), worst_channel(r, ref, m)
            lines.append(
                f"| {m} | {dt * 1e3:g} | {c['point_max']:.2%} ({wp[1]} {wp[2]}, {wp[3]:.1f} Hz) "
                f"| {c['point_rms']:.2%} | {c['peak_max']:.2%} ({wk[1]} {wk[2]}, {wk[3]:.1f} Hz) "
                f"| {c['peak_rms']:.2%} | {cost} |")
        if not (runs[(m, 1e-3)]["diverged"] or runs[(m, 5e-4)]["diverged"]
                or ref["diverged"]):
            e1, e05 = (compare(runs[(m, dt)], ref, m)["point_rms"] for dt in (1e-3, 5e-4))
            ratios.append(f"{m} {e05 / e1:.2f}")
    lines += [
        "",
        "Convergence: rms pointwise difference at 0.5 ms over that at 1 ms: "
        f"{', '.join(ratios)}. A first-order method (semi-implicit Euler) predicts "
        f"(0.5 - {REF_DT * 1e3:g}) / (1 - {REF_DT * 1e3:g}) = "
        f"{(0.5 - REF_DT * 1e3) / (1 - REF_DT * 1e3):.3f}.",
        "",
        "Costs are of the `simulate` call (settling + 40 s excitation) in one worker process, "
        f"{args.workers} runs at a time on the 2 cores, which other users' jobs may share: wall "
        "time is the noisier number, CPU time the steadier. CPU ms per step = CPU / ((settled-at "
        "+ 40 s) / dt).",
        "",
    ]
    text = "\n".join(lines)
    Path(args.out).write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main()

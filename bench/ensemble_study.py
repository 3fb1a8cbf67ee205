"""Ensembles against the long record: criterion surfaces of thesis grids (docs/signal.md).

For a few Table 3-5 pair grids, the criterion of every node is computed with the thesis's
single long record (`simulation.ensemble: 1`) and with K shorter records (`ensemble: K`),
each for several excitation seeds. The seeds' spread of the long-record criterion is the
estimation noise (what another 40 s of random vibration would change); the ensemble is
acceptable where its surfaces, chosen nodes and criteria differ from the long record's by no
more than that.

The reference is SYNTHETIC: the model's gains at `thesis_grid` (Table 4-1 outcome) with 5 %
noise, simulated as one long record with its own seed (REFERENCE_SEED), so that no model run
shares its excitation (as none would share a measurement's). The pairs' other parameters are
held at `thesis_grid`, so each surface's true node is on the grid.

    python bench/ensemble_study.py --out bench/out/ensemble [--ensembles 1,4] [--seeds 4]

Writes ensemble_surfaces.parquet (pair, motion, node, the two values, ensemble, seed,
criterion), ensemble_summary.json and ensemble_summary.md (tables below) and prints the md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.model import names, params as params_lib
from mjx_shm.search import evaluate
from mjx_shm.simulate import settings as settings_lib
from mjx_shm.simulate.settings import SimSettings

REFERENCE_SEED = 10_000      # the synthetic reference's excitation: no model run uses it
SEED_STEP = 100              # model seed s: signal_seed = s * SEED_STEP (< the records' 1000)
DEFAULT_PAIRS = "vertical:Sp,Ds;fore_aft:Sto,Dsb;lateral:Swx,Dwx"


def pair_rows(base: np.ndarray, a: str, b: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thetas (n, 32), values of a (n,), values of b (n,)) of the pair's Table 3-5 grid."""
    va, vb = np.meshgrid(params_lib.grid_values(a), params_lib.grid_values(b), indexing="ij")
    va, vb = va.ravel(), vb.ravel()
    th = np.repeat(base[None], va.size, 0)
    th[:, names.PARAM_INDEX[a]], th[:, names.PARAM_INDEX[b]] = va, vb
    return th, va, vb


def surfaces(settings: SimSettings, ref, criterion: str, pairs, base) -> pd.DataFrame:
    """Criterion of every node of every pair (one simulation batch per call)."""
    ev = evaluate.SimEvaluator(settings, ref, criterion=criterion)
    try:
        rows = [(m, *pair_rows(base, a, b), a, b) for m, a, b in pairs]
        res = ev.evaluate_many([(m, th) for m, th, *_ in rows])
    finally:
        ev.close()
    frames = []
    for (m, th, va, vb, a, b), r in zip(rows, res):
        frames.append(pd.DataFrame({"pair": f"{a}/{b}", "motion": m, "node": np.arange(len(va)),
                                    "value_a": va, "value_b": vb,
                                    "criterion": r.criterion, "diverged": r.diverged}))
    return pd.concat(frames, ignore_index=True)


def summarise(df: pd.DataFrame, ensembles) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per pair and ensemble: the nodes chosen over the seeds, the criterion at the chosen
    node, and the differences from the long record measured in its seeds' spread."""
    long = df[df.ensemble == 1]
    rows, surf = [], []
    for pair, g in df.groupby("pair", sort=False):
        gl = long[long.pair == pair].pivot(index="node", columns="seed", values="criterion")
        noise = gl.std(axis=1, ddof=1)                          # per node, over the seeds
        mean_l = gl.mean(axis=1)
        best_l = mean_l.idxmin()
        for k in ensembles:
            gk = g[g.ensemble == k].pivot(index="node", columns="seed", values="criterion")
            chosen = gk.idxmin(axis=0)                          # per seed
            cmin = gk.min(axis=0)
            mean_k = gk.mean(axis=1)
            # A node is "within noise" of the long record's best if its long-record mean
            # criterion exceeds the best's by at most 2 standard errors of their difference.
            thr = mean_l[best_l] + 2.0 * np.hypot(noise, noise[best_l]) / np.sqrt(gl.shape[1])
            ok = mean_l <= thr
            node = g.drop_duplicates("node").set_index("node")
            rows.append({
                "pair": pair, "motion": g.motion.iloc[0], "ensemble": k, "seeds": gk.shape[1],
                "nodes": gk.shape[0],
                "chosen": ", ".join(f"{node.value_a[n]:g}/{node.value_b[n]:g}"
                                    for n in chosen.to_numpy()),
                "chosen_within_noise": float(ok[chosen.to_numpy()].mean()),
                "criterion_min_mean": float(cmin.mean()),
                "criterion_min_sd": float(cmin.std(ddof=1)) if gk.shape[1] > 1 else np.nan,
                "surface_bias_rel": float(np.median(np.abs(mean_k - mean_l) / mean_l)),
                "surface_noise_rel": float(np.median(gk.std(axis=1, ddof=1) / mean_k)),
                "bias_over_noise": float(np.median(np.abs(mean_k - mean_l) / noise)),
            })
            surf.append(pd.DataFrame({"pair": pair, "ensemble": k, "node": mean_k.index,
                                      "mean": mean_k.to_numpy(),
                                      "sd": gk.std(axis=1, ddof=1).to_numpy()}))
    return pd.DataFrame(rows), pd.concat(surf, ignore_index=True)


def markdown_table(df: pd.DataFrame) -> str:
    """A DataFrame as a markdown table (floats to 3 significant digits)."""
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)        # noqa: E731
    lines = ["| " + " | ".join(df.columns) + " |", "|" + "---|" * len(df.columns)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |"
              for row in df.itertuples(index=False)]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--ensembles", default="1,4")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--pairs", default=DEFAULT_PAIRS,
                    help="motion:A,B;motion:C,D;... (Table 3-5 grids)")
    ap.add_argument("--criterion", default="original")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--backend", default="auto")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not 2 <= args.seeds <= settings_lib.ENSEMBLE_SEED_STRIDE // SEED_STEP - 1:
        ap.error(f"--seeds: 2..{settings_lib.ENSEMBLE_SEED_STRIDE // SEED_STEP - 1} (a spread "
                 "needs two; more would reuse an ensemble record's seed)")
    ensembles = [int(k) for k in args.ensembles.split(",")]
    if 1 not in ensembles:
        ensembles = [1] + ensembles
    pairs = [(p.split(":")[0], *p.split(":")[1].split(",")) for p in args.pairs.split(";")]
    base = params_lib.get_set("thesis_grid").to_array()
    settings = SimSettings(duration=args.duration, backend=args.backend, chunk_size=256)

    t0 = time.perf_counter()
    ref_settings = dataclasses.replace(settings, signal_seed=REFERENCE_SEED)
    df_ref, meta = evaluate.synthesize_table(base, ref_settings, seed=0, noise=0.05,
                                             label="thesis_grid")
    ref = reference_lib.Reference(table=reference_lib.validate_reference(df_ref),
                                  synthetic=True, meta=meta)
    frames, walls = [], {}
    for k in ensembles:
        for s in range(args.seeds):
            t1 = time.perf_counter()
            st = dataclasses.replace(settings, ensemble=k, signal_seed=s * SEED_STEP)
            d = surfaces(st, ref, args.criterion, pairs, base)
            d["ensemble"], d["seed"] = k, s * SEED_STEP
            frames.append(d)
            walls[f"K={k} seed={s * SEED_STEP}"] = round(time.perf_counter() - t1, 1)
            print(f"ensemble {k}, seed {s * SEED_STEP}: {walls[f'K={k} seed={s * SEED_STEP}']} s",
                  flush=True)
    df = pd.concat(frames, ignore_index=True)
    df["synthetic_reference"] = True
    df.to_parquet(out / "ensemble_surfaces.parquet")
    summary, surf = summarise(df, ensembles)
    surf.to_parquet(out / "ensemble_mean_surfaces.parquet")
    info = {"date": date.today().isoformat(), "machine": platform.processor() or platform.machine(),
            "cores": __import__("os").cpu_count(), "backend": args.backend,
            "criterion": args.criterion, "duration_s": args.duration, "walls_s": walls,
            "total_s": round(time.perf_counter() - t0, 1), "reference": "SYNTHETIC thesis_grid, "
            f"5 % noise, long record, signal seed {REFERENCE_SEED}"}
    (out / "ensemble_summary.json").write_text(json.dumps(
        {"info": info, "summary": summary.to_dict("records")}, indent=1, default=float))
    md = (f"SYNTHETIC reference ({info['reference']}); criterion {args.criterion}; "
          f"{info['date']}, {info['cores']} cores, backend {args.backend}\n\n"
          + markdown_table(summary))
    (out / "ensemble_summary.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    main()

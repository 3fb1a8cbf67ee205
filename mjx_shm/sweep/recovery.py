"""Recovery through the sweep itself: does a sweep's search find parameters that are known?

`mjx-shm recover --sweep FILE --hidden N` draws N hidden sets: every parameter the sweep tunes
at a random node of its grid (seeded), every other parameter at the start set's value, so the
truth is reachable. Each hidden set becomes SYNTHETIC references in up to three conditions:

  same     noise-free, simulated with the sweep's own excitation (the fit's records);
  other    noise-free, another excitation (signal seed + 10 (k + 1), as `identify.recovery`);
  noisy    the same other excitation, gains times (1 + noise N(0, 1)) (`evaluate.
           noisy_gains_table`), the condition of a measurement.

and the sweep is run on each (`runner.run_sweep`, the whole search with its store, each in its
own folder, all sharing one `Simulation`), once per strategy asked for. Per set and
parameter the table gives the hidden and found values, the error in grid nodes (index on the
parameter's grid axis) and in u (`search.space`), the identify label at the truth (the noisy
condition's analysis at the hidden set), and whether the found answer's 95 % interval covers
the truth; per set: the total criterion at found, truth and start, the gap left
R = (C_found - C_truth) / (C_start - C_truth), the stop reason and the wall time.

All references and results are SYNTHETIC: they test the search, not the model.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm.criterion import reference as reference_lib
from mjx_shm.identify import information
from mjx_shm.model import names
from mjx_shm.search import evaluate
from mjx_shm.search.least_squares import LeastSquaresSettings
from mjx_shm.simulate.simulation import Simulation
from mjx_shm.sweep.blocks import STRATEGIES, ReferenceSpec
from mjx_shm.sweep.config import SweepConfig
from mjx_shm.sweep.fitting import grid_space
from mjx_shm.sweep.identify_step import identify_after_search
from mjx_shm.sweep.runner import run_sweep
from mjx_shm.sweep.store import SweepMismatch

log = logging.getLogger(__name__)

CONDITIONS = ("same", "other", "noisy")
SEED_STRIDE = 10            # set k's other excitation: signal_seed + SEED_STRIDE (k + 1)


@dataclasses.dataclass(frozen=True)
class RecoverySpec:
    """A recovery study of a sweep.

    Attributes:
      hidden: hidden sets N.
      seed: draws of the hidden nodes (and, + k, of set k's noise).
      noise: relative gain noise of the `noisy` condition.
      conditions: which of `CONDITIONS`.
      strategies: the sweep strategies run on every reference.
      labels: run the identifiability analysis at the truth (noisy reference) for the labels.
      identify: run the sweep's own analysis at its answer (the intervals' coverage).
    """

    hidden: int = 8
    seed: int = 0
    noise: float = 0.05
    conditions: tuple[str, ...] = CONDITIONS
    strategies: tuple[str, ...] = ("least_squares",)
    labels: bool = True
    identify: bool = True

    def __post_init__(self):
        if self.hidden < 1:
            raise ValueError(f"recover: --hidden must be >= 1, got {self.hidden}")
        if not self.noise >= 0:
            raise ValueError(f"recover: --noise must be >= 0, got {self.noise}")
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad or not self.conditions:
            raise ValueError(f"recover: unknown condition(s) {bad} (valid: "
                             f"{', '.join(CONDITIONS)})")
        bad = [s for s in self.strategies if s not in STRATEGIES]
        if bad or not self.strategies:
            raise ValueError(f"recover: unknown strategy(ies) {bad} (valid: "
                             f"{', '.join(STRATEGIES)})")


def grid_axes(config: SweepConfig) -> dict[str, np.ndarray]:
    """Each tuned parameter's grid nodes (the union over the pairs that search it)."""
    axes: dict[str, set] = {}
    for g in config.pairs:
        for axis in (g.stiffness, g.damping):
            axes.setdefault(axis.name, set()).update(float(v) for v in axis.values)
    return {n: np.array(sorted(v)) for n, v in axes.items()}


def hidden_sets(config: SweepConfig, n: int, seed: int) -> np.ndarray:
    """(n, 32): the start set with every tuned parameter at a random node of its grid."""
    rng = np.random.default_rng(seed)
    base = config.start_theta()
    out = np.repeat(base[None], n, axis=0)
    for name, nodes in grid_axes(config).items():
        out[:, names.PARAM_INDEX[name]] = rng.choice(nodes, size=n)
    return out


def node_error(nodes: np.ndarray, hidden: float, found: float) -> int:
    """Nodes between the found value's nearest grid node and the hidden one (signed)."""
    near = lambda v: int(np.argmin(np.abs(nodes - v)))                 # noqa: E731
    return near(found) - near(hidden)


def _reference(config: SweepConfig, sim: Simulation, theta, k: int, condition: str,
               noise: float, seed: int, folder: Path) -> Path:
    """Set k's SYNTHETIC reference in `condition`, written to `folder` (returns its path)."""
    settings = config.simulation.long_record()
    level = noise if condition == "noisy" else 0.0
    signal_seed = None if condition == "same" else settings.signal_seed + SEED_STRIDE * (k + 1)
    df, meta = evaluate.synthesize_table(theta, settings, seed + k, level, f"hidden set {k}",
                                         simulation=sim, signal_seed=signal_seed)
    meta["note"] = f"SYNTHETIC: recovery study, hidden set {k}, condition {condition}"
    path = folder / f"reference_{condition}.parquet"
    folder.mkdir(parents=True, exist_ok=True)
    reference_lib.write_reference(df, path, synthetic=True, meta=meta)
    return path


def _total(ev, theta, motions) -> float:
    res = ev.evaluate_many([(m, np.asarray(theta)[None]) for m in motions])
    return float(sum(r.criterion[0] for r in res))


def recover(config: SweepConfig, spec: RecoverySpec, out: str | Path) -> dict:
    """The study (module docstring). Returns {"params": DataFrame, "sets": DataFrame} (also
    written to `out` as recovery_params.parquet and recovery_sets.parquet)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hidden = hidden_sets(config, spec.hidden, spec.seed)
    axes = grid_axes(config)
    space = grid_space(config.pairs)
    motions = tuple(dict.fromkeys(g.motion for g in config.pairs))
    start = config.start_theta()
    settings = config.simulation
    sim = Simulation(settings)
    param_rows, set_rows = [], []
    try:
        for k, theta in enumerate(hidden):
            folder = out / f"set_{k}"
            refs = {c: _reference(config, sim, theta, k, c, spec.noise, spec.seed, folder)
                    for c in spec.conditions}
            labels = {}
            if spec.labels:
                noisy = refs.get("noisy") or _reference(config, sim, theta, k, "noisy",
                                                        spec.noise, spec.seed, folder)
                cfg = dataclasses.replace(config, reference=ReferenceSpec(file=noisy))
                got = identify_after_search(cfg, theta, folder / "identify_at_truth",
                                            reference=reference_lib.load_reference(noisy))
                labels = dict(zip(got["summary"]["param"], got["summary"]["label"]))
            for condition, ref_path in refs.items():
                ref = reference_lib.load_reference(ref_path)
                ev = evaluate.SimEvaluator(settings, ref, criterion=config.criterion.name,
                                           g_ref=config.criterion.g_ref, simulation=sim)
                c_truth, c_start = _total(ev, theta, motions), _total(ev, start, motions)
                for strategy in spec.strategies:
                    run_out = folder / f"{condition}_{strategy}"
                    ls = ((config.least_squares or LeastSquaresSettings())
                          if strategy == "least_squares" else None)
                    cfg = dataclasses.replace(
                        config, reference=ReferenceSpec(file=ref_path), output=run_out,
                        strategy=strategy, least_squares=ls,
                        identify=config.identify if spec.identify else None)
                    t0 = time.perf_counter()
                    result = _run(cfg, ev)
                    wall = time.perf_counter() - t0
                    found = result.theta
                    c_found = float(result.passes[-1].total)
                    gap = c_start - c_truth
                    intervals = _intervals(run_out)
                    rows = []
                    u_h = space.to_u(space.free_of(theta))
                    u_f = space.to_u(space.free_of(found))
                    for j, name in enumerate(space.names):
                        i = names.PARAM_INDEX[name]
                        lo, hi, half = intervals.get(name, (np.nan, np.nan, np.nan))
                        rows.append({
                            "set": k, "condition": condition, "strategy": strategy,
                            "param": name, "hidden": theta[i], "found": found[i],
                            "start": start[i], "node_error": node_error(axes[name], theta[i],
                                                                        found[i]),
                            "log_error": float(u_f[j] - u_h[j]),
                            "label_at_truth": labels.get(name, ""),
                            "ci95_lower": lo, "ci95_upper": hi,
                            "covered": bool(lo <= theta[i] <= hi) if np.isfinite(lo) else None,
                            "half_width_u": half,
                            "interval_ratio": (abs(float(u_f[j] - u_h[j])) / half
                                               if half > 0 else np.nan),
                            "synthetic": True})
                    param_rows += rows
                    errs = np.abs([r["node_error"] for r in rows])
                    set_rows.append({
                        "set": k, "condition": condition, "strategy": strategy,
                        "criterion_found": c_found, "criterion_truth": c_truth,
                        "criterion_start": c_start,
                        "gap_left": (c_found - c_truth) / gap if gap > 0 else np.nan,
                        "on_node": int((errs == 0).sum()), "within_one": int((errs <= 1).sum()),
                        "params": len(rows), "stop": result.stop_reason, "wall_s": wall,
                        "noise": _fit_noise(run_out), "synthetic": True})
                    log.info("recover: set %d %s %s: R %.3g, %d of %d within one node, %.0f s",
                             k, condition, strategy, set_rows[-1]["gap_left"],
                             set_rows[-1]["within_one"], len(rows), wall)
    finally:
        sim.close()
    params_df, sets_df = pd.DataFrame(param_rows), pd.DataFrame(set_rows)
    params_df.to_parquet(out / "recovery_params.parquet", index=False)
    sets_df.to_parquet(out / "recovery_sets.parquet", index=False)
    cal = calibration(params_df, _calibrated_strategy(config, spec))
    cal.update(sweep=config.name, hidden=spec.hidden, seed=spec.seed, noise=spec.noise,
               synthetic=True)
    (out / CALIBRATION).write_text(json.dumps(cal, indent=2) + "\n")
    (out / "recovery.md").write_text(summary_markdown(params_df, sets_df, config, spec)
                                     + calibration_markdown(cal))
    return {"params": params_df, "sets": sets_df, "calibration": cal}


def _run(config: SweepConfig, evaluator):
    """The sweep of one reference: resumed where its folder holds the same run (a recovery
    study run again continues where it stopped), started afresh (the old folder moved aside,
    and logged) where it holds another."""
    try:
        return run_sweep(config, evaluator=evaluator, progress=False)
    except SweepMismatch as err:
        log.info("recover: %s; starting it afresh", err)
        return run_sweep(config, evaluator=evaluator, restart=True, progress=False)


def _fit_noise(run_out: Path) -> float:
    """The criterion's estimation noise at the answer that the strategy measured (manifest
    `fit.noise`; 0 where it measured none, nan for the pair-wise search)."""
    try:
        fit = json.loads((run_out / "sweep.json").read_text()).get("fit")
    except (OSError, ValueError):
        return np.nan
    return float(fit.get("noise", np.nan)) if fit else np.nan


def _intervals(run_out: Path) -> dict[str, tuple[float, float, float]]:
    """The sweep's own identify intervals at its answer, where it ran: per parameter the
    95 % interval in theta and its half width in u (quantile x se_u)."""
    path = run_out / "identify.parquet"
    if not path.is_file():
        return {}
    df = pd.read_parquet(path)
    half = (df["quantile"] if "quantile" in df else information.Z95) * df["se_u"]
    return {r.param: (float(r.ci95_lower), float(r.ci95_upper), float(h))
            for r, h in zip(df.itertuples(), half)}


# --- Calibration of the intervals (information.py, "Calibration"). -------------------------

CALIBRATION = "calibration.json"
CALIBRATION_CONDITIONS = ("other", "noisy")    # the fit's excitation is not the reference's
CALIBRATED_LABELS = ("determined", "weakly determined")
COVERAGE = 0.95                                # the intervals' nominal level


def _calibrated_strategy(config: SweepConfig, spec: RecoverySpec) -> str:
    """The strategy whose intervals are calibrated: the sweep's own where it ran."""
    return config.strategy if config.strategy in spec.strategies else spec.strategies[0]


def _scale_for(ratios: np.ndarray) -> float:
    """The factor (>= 1) on the half widths under which COVERAGE of `ratios` (|u_found -
    u_truth| / half width) are covered; 1 where there are none."""
    if not len(ratios):
        return 1.0
    return float(max(1.0, np.quantile(ratios, COVERAGE, method="higher")))


def calibration(params: pd.DataFrame, strategy: str) -> dict:
    """The interval calibration of a recovery study: over the fits of `strategy` whose
    reference's excitation is not the fit's (CALIBRATION_CONDITIONS) and the parameters labelled
    determined or weakly determined at the truth, the factor on the half widths that makes
    COVERAGE of them cover the truth (`interval_scale`), their coverage before it, and a
    leave-one-set-out estimate of the coverage after it (the factor from the other sets
    applied to each set: how a calibration from such a study does on a new reference)."""
    need = {"interval_ratio", "label_at_truth", "condition", "strategy", "set"}
    rows = (params[(params["strategy"] == strategy)
                   & params["condition"].isin(CALIBRATION_CONDITIONS)
                   & params["label_at_truth"].isin(CALIBRATED_LABELS)]
            if need <= set(params.columns) else params.iloc[:0])
    rows = rows[np.isfinite(rows["interval_ratio"].astype(float))] if len(rows) else rows
    ratio = rows["interval_ratio"].to_numpy(dtype=float) if len(rows) else np.zeros(0)
    scale = _scale_for(ratio)
    held_out = []
    for k in (rows["set"].unique() if len(rows) else []):
        mine = (rows["set"] == k).to_numpy()
        held_out += list(ratio[mine] <= _scale_for(ratio[~mine]))
    return {"interval_scale": scale, "strategy": strategy,
            "conditions": list(CALIBRATION_CONDITIONS), "labels": list(CALIBRATED_LABELS),
            "parameters": int(len(ratio)), "nominal": COVERAGE,
            "coverage_uncalibrated": float(np.mean(ratio <= 1.0)) if len(ratio) else None,
            "coverage_calibrated_in_sample": float(np.mean(ratio <= scale)) if len(ratio)
            else None,
            "coverage_cross_validated": float(np.mean(held_out)) if held_out else None}


def calibration_markdown(cal: dict) -> str:
    """The study's calibration section (recovery.md)."""
    if not cal["parameters"]:
        return ("\n## Interval calibration\n\nNo fit with another excitation and an interval "
                "at a determined or weakly determined parameter: nothing to calibrate "
                "(conditions other/noisy and the sweep's identify step are needed).\n")
    pct = lambda v: "-" if v is None else f"{v:.2f}"                   # noqa: E731
    return (f"\n## Interval calibration\n\n"
            f"Over {cal['parameters']} determined or weakly determined parameters of the "
            f"{cal['strategy']} fits with another excitation ({', '.join(cal['conditions'])}): "
            f"the 95 % intervals covered the truth in {pct(cal['coverage_uncalibrated'])} of "
            f"cases; half widths x {cal['interval_scale']:.3g} cover "
            f"{pct(cal['coverage_calibrated_in_sample'])} of them (in sample) and "
            f"{pct(cal['coverage_cross_validated'])} leaving each set out (the factor from the "
            f"other sets). A sweep of this definition uses it with `identify: {{calibration: "
            f"{CALIBRATION}}}` (the file beside this report).\n")


AT_TRUTH_RTOL = 1e-6     # C_found within this fraction of C_start - C_truth counts as the truth's


def at_or_below_truth(sets: pd.DataFrame, margin=0.0) -> pd.Series:
    """Per fit: the criterion found is at or below the truth's plus `margin` (and within
    `AT_TRUTH_RTOL` of the start's gap: a noise-free truth's criterion is 0 up to round-off)."""
    gap = (sets["criterion_start"] - sets["criterion_truth"]).abs()
    return sets["criterion_found"] <= sets["criterion_truth"] + margin + AT_TRUTH_RTOL * gap


def summary_markdown(params: pd.DataFrame, sets: pd.DataFrame, config: SweepConfig,
                     spec: RecoverySpec) -> str:
    """The study's tables per strategy and condition (SYNTHETIC)."""
    md = [f"# Recovery study of sweep {config.name!r} (SYNTHETIC references)", "",
          f"{spec.hidden} hidden sets at random grid nodes of the {params['param'].nunique()} "
          f"tuned parameters (seed {spec.seed}); the other parameters at the start set's "
          f"values. Conditions: same = noise-free with the fit's excitation, other = "
          f"noise-free with another excitation, noisy = {spec.noise:g} relative noise with "
          f"another excitation. R = (C_found - C_truth) / (C_start - C_truth).", "",
          "C_found <= C_truth counts the fits whose criterion is at or below the truth's; "
          "'+ noise' allows the criterion's estimation noise at the answer, the margin within "
          "which the least-squares strategy undoes moves (docs/search.md).", "",
          "| strategy | condition | sets | median R | max R | C_found <= C_truth | "
          "C_found <= C_truth + noise | on node | within one node | determined at truth "
          "within one node | 95 % intervals covering (determined + weakly) | median wall s |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (strategy, condition), s in sets.groupby(["strategy", "condition"], sort=False):
        p = params[(params["strategy"] == strategy) & (params["condition"] == condition)]
        det = p[p["label_at_truth"] == "determined"]
        det_ok = f"{(det['node_error'].abs() <= 1).mean():.2f} of {len(det)}" if len(det) else "-"
        cov = p[p["label_at_truth"].isin(["determined", "weakly determined"])
                & p["covered"].notna()]
        cov_s = f"{cov['covered'].astype(bool).mean():.2f} of {len(cov)}" if len(cov) else "-"
        md.append(
            f"| {strategy} | {condition} | {len(s)} | {s['gap_left'].median():.3g} | "
            f"{s['gap_left'].max():.3g} | "
            f"{int(at_or_below_truth(s).sum())} of {len(s)} | "
            f"{int(at_or_below_truth(s, s['noise'].fillna(0.0)).sum())} of {len(s)} | "
            f"{s['on_node'].sum()} of {s['params'].sum()} | "
            f"{s['within_one'].sum()} of {s['params'].sum()} | {det_ok} | {cov_s} | "
            f"{s['wall_s'].median():.0f} |")
    if params["label_at_truth"].astype(bool).any():
        md += ["", "Per identify label at the truth (the noisy reference's analysis at the hidden "
               "set): how often the answer is within one node, and how often its 95 % interval "
               "covers the truth (the labels' calibration).", "",
               "| strategy | condition | label at truth | parameters | within one node | "
               "interval covers the truth |", "|---|---|---|---|---|---|"]
        for (strategy, condition, label), p in params.groupby(
                ["strategy", "condition", "label_at_truth"], sort=False):
            cov = p[p["covered"].notna()]
            md.append(f"| {strategy} | {condition} | {label or '-'} | {len(p)} | "
                      f"{(p['node_error'].abs() <= 1).mean():.2f} | "
                      + (f"{cov['covered'].astype(bool).mean():.2f}" if len(cov) else "-")
                      + " |")
    return "\n".join(md) + "\n"

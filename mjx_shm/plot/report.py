"""The report of a sweep's results folder: PNG figures and a Markdown summary.

`make_report(out_dir)` reads what the sweep wrote (`mjx_shm.sweep.store`: nodes.parquet,
passes.parquet, sweep.json, sweep.yaml) and, when present, gains.parquet (tidy gains of
the reference and of the best model after each pass) and writes

  out_dir/plots/gains_<motion>.png              gains and coherence (thesis Figs 4.4-4.6)
  out_dir/plots/surface_p<pass>_s<step>_<pair>.png   criterion over a grid (Appendix B)
  out_dir/plots/criterion_history.png           criterion per motion against pass
  out_dir/plots/refine_history.png              gradient refinement (refine.parquet, if any)
  out_dir/report.md                             summary linking them

A synthetic reference (sweep.yaml `reference: synthetic`, gains source
"reference_synthetic", or file metadata ``synthetic=true``) is called **SYNTHETIC**.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from mjx_shm import files
from mjx_shm.model import names, params as params_mod
from mjx_shm.model.params import PARAM_UNITS
from mjx_shm.plot import figures
from mjx_shm.search.grid import Axis
from mjx_shm.sweep.store import MANIFEST, NODES, PASSES, REFINE_HISTORY as REFINE, atomic_write

log = logging.getLogger(__name__)

GAINS = "gains.parquet"
REFERENCE_FILES = ("reference_synthetic.parquet", "reference.parquet")
PLOTS, REPORT = "plots", "report.md"
_OUR_PNGS = ("gains_*.png", "surface_p*_s*_*.png", "criterion_history.png",
             "refine_history.png")
IDENTIFY = "identify_report.md"  # mjx_shm.identify.study.REPORT (its figures are in plots/)
IDENTIFY_TABLE = "identify.parquet"  # mjx_shm.identify.study.SUMMARY
LABELS = ("determined", "weakly determined", "not determined")   # identify.information.LABELS

# What each criterion measures (docs/response.md), for the report's opening.
CRITERION_TEXT = {
    "new": "the new criterion (Eqs 6.1-6.4): per seat motion, the root mean square over the "
           "three segments and the band's frequencies of (G_model - G_ref) / sqrt(G_ref), "
           "summed over the motions. 0 is a perfect match; with a reference of relative noise "
           "e it is about e x sqrt(mean gain) per motion at the true parameters",
    "original": "the thesis's criterion (Eqs 3.2-3.7): per seat motion, the root mean square "
                "over frequency of the gains' errors relative to G_rel, weighted down above "
                "1 Hz by 1/f^2, summed over the motions. 0 is a perfect match",
}


def surface_name(pass_index: int, step: int, pair: str) -> str:
    """File name of a criterion surface, e.g. ``surface_p1_s0_Sp_Ds.png``."""
    return f"surface_p{pass_index}_s{step}_{re.sub(r'[^A-Za-z0-9_.-]', '_', pair)}.png"


def _true(value) -> bool:
    return str(value).strip().lower() in ("true", "1", "yes")


def _parquet(path: Path) -> tuple[pd.DataFrame, dict[str, str]]:
    table = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()
            if k != b"pandas"}
    return table.to_pandas(), meta


def load_gains(out: Path) -> tuple[pd.DataFrame | None, bool]:
    """gains.parquet, with a reference file of the folder appended when it has no
    reference rows; returns (table or None, whether any file says synthetic)."""
    if not (out / GAINS).exists():
        return None, False
    df, meta = _parquet(out / GAINS)
    synthetic = _true(meta.get("synthetic", "false"))
    if "source" not in df:
        df["source"] = "model"
    if not df["source"].isin(figures.REFERENCE_SOURCES).any():
        for name in REFERENCE_FILES:
            if (out / name).exists():
                ref, rmeta = _parquet(out / name)
                syn = _true(rmeta.get("synthetic", "false")) or name.startswith("reference_syn")
                synthetic |= syn
                ref = ref.assign(source="reference_synthetic" if syn else "reference", node=np.nan)
                df = pd.concat([df, ref], ignore_index=True)
                break
    synthetic |= bool((df["source"] == "reference_synthetic").any())
    return df, synthetic


def _reference_spec(out: Path, manifest: dict):
    """The sweep's `reference:` settings: the manifest's, else sweep.yaml's (None if neither)."""
    spec = manifest.get("reference")
    if spec is None and (out / "sweep.yaml").exists():
        try:
            spec = (files.read_yaml(out / "sweep.yaml") or {}).get("reference")
        except (files.YamlError, AttributeError):     # not a mapping either
            spec = None
    return spec


def reference_info(out: Path, manifest: dict, gains_synthetic: bool = False
                   ) -> tuple[bool | None, str]:
    """Whether the reference is synthetic (None: unknown) and a one-line description."""
    spec = _reference_spec(out, manifest)
    synthetic, text = None, "unknown (no reference settings or metadata in the folder)"
    if isinstance(spec, dict) and spec.get("synthetic") not in (None, False):
        s = spec["synthetic"] if isinstance(spec["synthetic"], dict) else {}
        synthetic = True
        text = (f"simulated from parameter set `{s.get('params', 'thesis_grid')}` "
                f"with seed {s.get('seed', 0)}, noise {s.get('noise', 0.05)}")
    elif isinstance(spec, dict) and spec.get("file"):
        synthetic, text = False, f"file `{spec['file']}`"
    elif isinstance(spec, str):
        text = spec
    for name in REFERENCE_FILES:
        if (out / name).exists():
            meta = pq.read_schema(out / name).metadata or {}
            if _true(meta.get(b"synthetic", b"false").decode()):
                synthetic = True
                text += f"; table `{name}` (metadata synthetic=true)"
            elif synthetic is None:
                synthetic, text = False, f"table `{name}`"
    if gains_synthetic:
        synthetic = True
    if synthetic:
        return True, f"**SYNTHETIC**: {text}; a known answer, not measured data"
    if synthetic is False:
        return False, f"measured ({text})"
    return None, text


def synthetic_source(out: Path, manifest: dict) -> str | None:
    """Name of the bundled parameter set a SYNTHETIC reference was simulated from (the
    known answer), or None: sweep.yaml ``reference: synthetic: params`` (default
    thesis_grid), else the ``params`` metadata of a synthetic reference table (in the
    folder, or the file sweep.yaml names)."""
    spec = _reference_spec(out, manifest)
    if isinstance(spec, dict) and spec.get("synthetic") not in (None, False):
        s = spec["synthetic"] if isinstance(spec["synthetic"], dict) else {}
        return str(s.get("params", "thesis_grid"))
    tables = [out / name for name in REFERENCE_FILES]
    if isinstance(spec, dict) and spec.get("file"):
        tables.append(Path(str(spec["file"])))
    for path in tables:
        meta = _table_meta(path)
        if _true(meta.get("synthetic", "false")) and meta.get("params"):
            return meta["params"]
    return None


def _table_meta(path: Path) -> dict[str, str]:
    """Metadata of a reference table (parquet schema, or a CSV's ``.meta.json``); {} if none."""
    try:
        if path.suffix.lower() == ".parquet" and path.is_file():
            return {k.decode(): v.decode() for k, v in
                    (pq.read_schema(path).metadata or {}).items() if k != b"pandas"}
        side = path.with_name(path.name + ".meta.json")
        if path.suffix.lower() == ".csv" and side.is_file():
            return {str(k): str(v) for k, v in json.loads(side.read_text()).items()}
    except (OSError, ValueError, UnicodeDecodeError):
        pass
    return {}


def known_answer(out: Path, manifest: dict) -> tuple[str, dict[str, float]] | None:
    """(set name, values) of the parameter set a SYNTHETIC reference was simulated from,
    when it is a bundled set (`params.SETS`); None otherwise."""
    name = synthetic_source(out, manifest)
    if name is None or name not in params_mod.SETS:
        return None
    return name, params_mod.get_set(name).to_dict()


def boundary_warnings(nodes: pd.DataFrame) -> list[str]:
    """Steps whose chosen values lie on or outside their grid's edges, or whose every
    node diverged (the same notes `search.loop.search_pair` logs)."""
    out = []
    grids = nodes[nodes["step"] >= 0]
    for (p, s), rows in grids.groupby(["pass", "step"], sort=True):
        where = f"pass {p} step {s} ({rows['motion'].iloc[0]} {rows['pair'].iloc[0]})"
        if rows["diverged"].astype(bool).all():
            out.append(f"{where}: every node diverged; incumbent kept")
        chosen, grid = rows[rows["chosen"].astype(bool)], rows[rows["node"] >= 0]
        if chosen.empty or grid.empty:
            continue
        notes = [Axis.from_values(n, np.unique(grid[n].to_numpy(float)))
                 .boundary(float(chosen[n].iloc[0])) for n in rows["pair"].iloc[0].split("/")]
        notes = [n for n in notes if n]
        if notes:
            out.append(f"{where}: chosen {'; '.join(notes)}")
    return out


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.6g}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(r) + " |" for r in rows])


def _passes(out: Path, nodes: pd.DataFrame) -> pd.DataFrame:
    """passes.parquet, or the same table rebuilt from the end-of-pass rows."""
    if (out / PASSES).exists():
        return pd.read_parquet(out / PASSES).sort_values("pass", ignore_index=True)
    ends = nodes[nodes["pair"] == "pass_end"]
    rows = []
    for p, g in ends.groupby("pass"):
        row = {"pass": p, **{f"criterion_{m}": c for m, c in zip(g["motion"], g["criterion"])}}
        row["total"] = float(g["criterion"].sum())
        row.update(g.iloc[-1][list(names.PARAM_NAMES)].to_dict())
        rows.append(row)
    df = pd.DataFrame(rows)
    if len(df):
        df["change"] = df["total"].diff()
    return df


def _determined_section(out: Path, manifest: dict, crit_name: str, synthetic: bool) -> list[str]:
    """The report's opening: what the data determine (identify.parquet at the answer), what
    the criterion measures, the noise a move had to beat, and whether a SYNTHETIC known
    answer was within the sweep's reach."""
    md = ["## What the data determine", ""]
    table = out / IDENTIFY_TABLE
    if table.is_file():
        summary = pd.read_parquet(table)
        for label in LABELS:
            rows = summary[summary["label"] == label]
            listed = ", ".join(f"{r.param} ({_fmt(r.ci95_lower)} .. {_fmt(r.ci95_upper)})"
                               for r in rows.itertuples()) or "none"
            md.append(f"- **{label}** ({len(rows)}): {listed}")
        k = float(summary["interval_scale"].iloc[0]) if "interval_scale" in summary else 1.0
        calibrated = (f"calibrated by a recovery study (half widths x {k:.3g})" if k != 1.0
                      else "linearised and uncalibrated (a recovery study, `mjx-shm recover`, "
                           "measures how often they cover known answers)")
        md += ["", "Intervals are 95 % Gauss-Newton intervals at the answer (section "
               f"Identifiability below), {calibrated}; a parameter that is not determined "
               "keeps a value the data do not support over its neighbours: read it as "
               "unknown.", ""]
    else:
        md += ["_No identifiability analysis in this folder (`identify: false`, or the sweep "
               "has not finished): every value below is reported with the same, unknown, "
               "confidence._", ""]
    fit = manifest.get("fit", {})
    md += [f"- Criterion: {CRITERION_TEXT.get(crit_name, crit_name or 'unknown')}."]
    if fit:
        head = (f"- Strategy: {fit.get('strategy')} ({fit.get('starts', 1)} start(s)), stop "
                f"{fit.get('stop_reason')}; ")
        if fit.get("noise"):
            md.append(head + f"the criterion's estimation noise at the answer (other "
                      f"excitation draws): {_fmt(fit.get('noise'))}. Moves that did not beat "
                      f"it were undone: {', '.join(fit.get('kept_at_start', [])) or 'none'} "
                      f"kept at the start.")
        else:
            md.append(head + "no excitation draws (the reference shares the model's "
                      "excitation, so they would measure nothing it contains): every move "
                      "stands, and the labels above say what the reference's noise leaves "
                      "undetermined.")
    elif manifest:
        md.append("- Strategy: pairwise (the thesis's two-parameter grid search).")
    unreachable = _unreachable(out, manifest) if synthetic else []
    if unreachable:
        md.append(f"- The SYNTHETIC reference's known answer is out of this sweep's reach: "
                  f"{len(unreachable)} parameters it does not tune differ from the answer "
                  f"set and stay at the start ({', '.join(unreachable[:8])}"
                  f"{', ...' if len(unreachable) > 8 else ''}), so a criterion of 0 cannot be "
                  f"reached and the tuned values absorb the difference.")
    return md + [""]


def _unreachable(out: Path, manifest: dict) -> list[str]:
    """Parameters that no pair tunes and whose start values differ from the synthetic
    reference's known answer set."""
    known = known_answer(out, manifest)
    passes = out / PASSES
    if known is None or not passes.is_file():
        return []
    first = pd.read_parquet(passes).sort_values("pass").iloc[0]
    tuned = set(manifest.get("fit", {}).get("free", []))
    nodes = out / NODES
    if nodes.is_file():
        pairs = pd.read_parquet(nodes, columns=["pair"])["pair"].unique()
        tuned |= {n for p in pairs for n in str(p).split("/")}
    return [n for n, v in known[1].items()
            if n not in tuned and n in first and not np.isclose(first[n], v)]


def _save(fig, path: Path) -> None:
    """The figure as PNG, replacing (never writing through) a link at `path`."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))


def make_report(out_dir: str | Path, *, surfaces: str = "all", all_dofs: bool = False) -> Path:
    """Write the plots and report.md of a sweep's results folder.

    Args:
      out_dir: the sweep's output folder (holds nodes.parquet).
      surfaces: "all" grids, "last" (the last pass's) or "none".
      all_dofs: gains figures with all six dofs instead of the required ones.

    Returns:
      Path of report.md.

    Raises:
      FileNotFoundError: `out_dir` has no nodes.parquet.
      ValueError: unknown `surfaces`.
    """
    out = Path(out_dir)
    if not (out / NODES).is_file():
        raise FileNotFoundError(f"{out}: no {NODES} (not a sweep results folder; "
                                f"run `mjx-shm sweep FILE.yaml` first)")
    if surfaces not in ("all", "last", "none"):
        raise ValueError(f"surfaces must be 'all', 'last' or 'none', got {surfaces!r}")
    nodes = pd.read_parquet(out / NODES)
    passes = _passes(out, nodes)
    manifest = json.loads((out / MANIFEST).read_text()) if (out / MANIFEST).exists() else {}
    gains, gains_syn = load_gains(out)
    synthetic, ref_text = reference_info(out, manifest, gains_syn)
    crit_name = str(nodes["criterion_name"].iloc[0]) if len(nodes) else ""
    plots = files.own_folder(out / PLOTS)        # a link there is replaced, not followed
    for pattern in _OUR_PNGS:              # a previous report's figures (e.g. dropped passes)
        for old in plots.glob(pattern):
            old.unlink()

    name = manifest.get("name") or out.name
    md = [f"# Sweep report: {name}", ""]
    if synthetic:
        md += ["> **SYNTHETIC reference**: the gains fitted here were simulated by the model "
               "itself, not measured.", ""]
    last = int(passes["pass"].max()) if len(passes) else 0
    grid_rows = nodes[nodes["step"] >= 0]
    md += [f"- Results folder: `{out}`", f"- Reference: {ref_text}",
           f"- Criterion: {crit_name or 'unknown'}",
           f"- Status: {manifest.get('status', 'unknown')}; passes done: {last}; stop reason: "
           f"{manifest.get('stop_reason') or 'n/a'}",
           f"- Nodes: {len(nodes)} rows stored ({len(grid_rows)} grid rows, "
           f"{len(nodes) - len(grid_rows)} end-of-pass checks); evaluations simulated over all runs "
           f"(those an interruption lost included): "
           f"{manifest.get('n_evaluated_total', 'unknown')}; last run: "
           f"{manifest.get('run_evaluated', 'unknown')} evaluated, "
           f"{manifest.get('run_skipped', 'unknown')} skipped (already stored or repeated)",
           f"- Diverged: {int(nodes['diverged'].astype(bool).sum())} rows "
           f"({int(grid_rows['diverged'].astype(bool).sum())} grid rows)", ""]

    md += _determined_section(out, manifest, crit_name, synthetic)

    tuned = list(dict.fromkeys(n for pair in grid_rows["pair"].unique() for n in pair.split("/")))
    if not tuned:                          # a fitting strategy: its free parameters
        tuned = list(manifest.get("fit", {}).get("free", []))
    if len(passes) and tuned:
        first, final = passes.iloc[0], passes.iloc[-1]
        md += ["## Tuned parameters", "", f"Start (pass 0) and final (pass {last}) values.", ""]
        header = ["parameter", "unit", "start", "final", "changed"]
        rows = [[n, PARAM_UNITS[n], _fmt(first[n]), _fmt(final[n]),
                 "yes" if first[n] != final[n] else ""] for n in tuned]
        known = known_answer(out, manifest) if synthetic else None
        if known is not None:
            set_name, values = known
            md[-2:] = [f"Start (pass 0) and final (pass {last}) values, and the **known answer**: "
                       f"the reference is SYNTHETIC, simulated from parameter set `{set_name}`, "
                       f"so a sweep that recovers it finds these values (to within its grid's "
                       f"resolution and the reference's noise).", ""]
            header += [f"known answer (SYNTHETIC, {set_name})", "final / known"]
            for row, n in zip(rows, tuned):
                k, f = values[n], float(final[n])
                row += [_fmt(k), _fmt(f / k) if k else ("1" if f == 0 else "")]
        md += _table(header, rows) + [""]

    md += ["## Criterion per pass", ""]
    if len(passes):
        cols = [c for c in passes.columns if c.startswith("criterion_")]
        md += _table(["pass", *[c.removeprefix("criterion_") for c in cols], "total", "change"],
                     [[str(int(r["pass"])), *[_fmt(r[c]) for c in cols], _fmt(r["total"]),
                       _fmt(r.get("change"))] for _, r in passes.iterrows()]) + [""]
        _save(figures.criterion_history(passes, crit_name), plots / "criterion_history.png")
        md += [f"![criterion history]({PLOTS}/criterion_history.png)", ""]
    else:
        md += ["_No finished pass yet._", ""]

    if (out / REFINE).exists():
        md += _refine_section(out, plots, crit_name)
    if (out / IDENTIFY).exists():       # written by the sweep's identify: step (docs/identify.md)
        md += (out / IDENTIFY).read_text().splitlines() + [""]

    warnings = list(manifest.get("boundary_warnings", [])) + boundary_warnings(nodes)
    md += ["## Boundary warnings", ""]
    md += ([f"- {w}" for w in dict.fromkeys(warnings)] + ["", "A chosen value on a grid's "
           "edge means the optimum may lie outside the grid (thesis Sec 6.1): widen it."]
           if warnings else ["None: every chosen value lies inside its grid."]) + [""]

    md += ["## Gains and coherence", ""]
    if gains is None:
        md += [f"_{GAINS} not found in the folder: gains figures skipped._", ""]
    else:
        motions = [m for m in names.MOTIONS if m in set(gains["motion"])]
        for m in motions:
            try:
                fig = figures.gains_figure(gains, m, all_dofs=all_dofs,
                                           synthetic=True if synthetic else None)
            except ValueError as err:
                md += [f"_{m}: {err}_", ""]
                continue
            _save(fig, plots / f"gains_{m}.png")
            md += [f"### {m}", "", f"![gains {m}]({PLOTS}/gains_{m}.png)", ""]
        if not motions:
            md += [f"_{GAINS} has no rows of a known motion._", ""]

    md += ["## Criterion surfaces", ""]
    steps = grid_rows[["pass", "step", "pair", "motion"]].drop_duplicates().sort_values(
        ["pass", "step"])
    if surfaces == "last":
        steps = steps[steps["pass"] == steps["pass"].max()]
    if surfaces == "none" or steps.empty:
        md += ["_Skipped._" if surfaces == "none" else "_No grid evaluated yet._", ""]
    else:
        for p, group in steps.groupby("pass", sort=True):
            md += [f"### Pass {p}", ""]
            for _, r in group.iterrows():
                fname = surface_name(int(p), int(r["step"]), r["pair"])
                _save(figures.criterion_surface(nodes, int(p), int(r["step"])), plots / fname)
                md += [f"- step {r['step']}: {r['pair']} in {r['motion']}", "",
                       f"  ![surface pass {p} step {r['step']} {r['pair']}]({PLOTS}/{fname})", ""]

    path = out / REPORT
    atomic_write(path, lambda tmp: tmp.write_text("\n".join(md)))
    log.info("report: %s", path)
    return path


def _refine_section(out: Path, plots: Path, crit_name: str) -> list[str]:
    """Report lines for refine.parquet: first and best rows, changed parameters, figure."""
    hist = pd.read_parquet(out / REFINE)
    md = ["## Gradient refinement", ""]
    ok = hist[hist["accepted"].astype(bool)]
    if ok.empty:
        return md + ["_refine.parquet has no accepted iteration._", ""]
    first, best = ok.iloc[0], ok.loc[ok["criterion"].idxmin()]
    crit_cols = [c for c in hist.columns if c.startswith("criterion_")]
    md += [f"Adam on bounded coordinates (docs/refine.md): {hist['start'].nunique()} start(s), "
           f"{len(hist)} evaluations; criterion {_fmt(first['criterion'])} -> "
           f"{_fmt(best['criterion'])} (start {int(best['start'])}, iteration "
           f"{int(best['iteration'])}), with a fixed-length settle. Best set: "
           "`params_refined.yaml`.", ""]
    md += _table(["", *[c.removeprefix("criterion_") for c in crit_cols], "total"],
                 [["first", *[_fmt(first[c]) for c in crit_cols], _fmt(first["criterion"])],
                  ["best", *[_fmt(best[c]) for c in crit_cols], _fmt(best["criterion"])]])
    changed = [n for n in names.PARAM_NAMES if n in hist and first[n] != best[n]]
    if changed:
        md += ["", *_table(["parameter", "unit", "first", "best"],
                           [[n, PARAM_UNITS[n], _fmt(first[n]), _fmt(best[n])]
                            for n in changed])]
    _save(figures.refine_history(hist, crit_name), plots / "refine_history.png")
    return md + ["", f"![refinement history]({PLOTS}/refine_history.png)", ""]

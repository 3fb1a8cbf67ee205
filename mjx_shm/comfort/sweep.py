"""`mjx-shm comfort --sweep FILE.yaml`: a comfort metric mapped over a grid of seat parameters
(or the ride speed), the whole grid simulated as one batch.

Definition (docs/comfort.md, example sweeps/comfort_seat.yaml):

    name: comfort_seat
    params: thesis_grid                 # base set: bundled name or params YAML
    ride: {road: C, speed: 80, duration: 12, seed: 0}     # or {file: ride.csv}
    skip: 2.0                           # s left out of the metrics (ramp-in, transient)
    metric: {location: head, axis: z, metric: vdv}
    grid:                               # one or two axes
      Sp: [60000, 95000, 130000]        # seat-pan contact stiffness, N/m
      Ds: [300, 750, 1500]              # seat-pan contact damping, N s/m
    simulation: {backend: auto, timestep: 0.001, sample_rate: 100, settle_time: 2.0}

Grid axes: the seat-contact parameters Sp, Ds, Sth, Dss, Sto, Dsb, or `speed` (km/h, a
synthetic road ride only: one ride per speed, each row with its own).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm import files
from mjx_shm.comfort import plots, run as run_lib, table
from mjx_shm.model import names, params as params_lib
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import stability

SEAT_PARAMS = ("Sp", "Ds", "Sth", "Dss", "Sto", "Dsb")
GRID_AXES = SEAT_PARAMS + ("speed",)
_KEYS = {"name", "params", "ride", "skip", "metric", "grid", "simulation", "method", "tau"}
_SIM_KEYS = {"backend", "timestep", "sample_rate", "settle_time"}


def load(path: str | Path) -> dict:
    """The checked definition, defaults filled in."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such sweep definition")
    spec = files.read_yaml(path, "comfort sweep definition") or {}
    if not isinstance(spec, dict):
        raise ValueError(f"{path}: a sweep definition is a mapping")
    unknown = set(spec) - _KEYS
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {sorted(unknown)}; known: {sorted(_KEYS)}")
    grid = spec.get("grid") or {}
    if not 1 <= len(grid) <= 2:
        raise ValueError(f"{path}: grid needs one or two axes, got {list(grid)}")
    for name, values in grid.items():
        if name not in GRID_AXES:
            raise ValueError(f"{path}: grid axis {name!r} is not one of {', '.join(GRID_AXES)}")
        if not isinstance(values, list) or not values:
            raise ValueError(f"{path}: grid axis {name!r} needs a list of values")
    ride = dict(spec.get("ride") or {"road": "C", "speed": 80.0})
    if ("file" in ride) == ("road" in ride):
        raise ValueError(f"{path}: ride needs one of road (with speed) or file")
    if "speed" in grid and "file" in ride:
        raise ValueError(f"{path}: a speed axis needs a synthetic road ride, not a file")
    sim = dict(spec.get("simulation") or {})
    if set(sim) - _SIM_KEYS:
        raise ValueError(f"{path}: unknown simulation key(s) {sorted(set(sim) - _SIM_KEYS)}")
    metric = {"location": "head", "axis": "z", "metric": "vdv", **(spec.get("metric") or {})}
    return dict(name=str(spec.get("name", path.stem)), params=str(spec.get("params",
                                                                            "thesis_grid")),
                ride=ride, skip=float(spec.get("skip", 2.0)), metric=metric,
                grid={k: [float(v) for v in vs] for k, vs in grid.items()},
                simulation=sim, method=str(spec.get("method", "fft")),
                tau=float(spec.get("tau", 1.0)))


def grid_points(grid: dict[str, list[float]]) -> pd.DataFrame:
    """Every combination of the grid axes, the first axis slowest."""
    return pd.DataFrame(list(itertools.product(*grid.values())), columns=list(grid))


def ride_of(spec: dict, speed: float | None):
    """The ride of `spec["ride"]` (`run.model_ride`), at `speed` km/h on a synthetic road
    (None: the ride's own speed), sampled at the simulation's time step."""
    r = spec["ride"]
    dt = float(spec["simulation"].get("timestep", 1e-3))
    if "file" in r:
        return run_lib.model_ride(file=Path(r["file"]), dt=dt)
    return run_lib.model_ride(road=r["road"], speed=float(speed if speed is not None
                                                          else r.get("speed", 80.0)),
                              duration=float(r.get("duration", 12.0)),
                              seed=int(r.get("seed", 0)), dt=dt)


def run(spec: dict, out: Path, base: str | None = None
        ) -> tuple[pd.DataFrame, pd.DataFrame, object]:
    """Simulates the grid as one batch and writes the table, the figure and a report.

    base: the bundled set completing a `params` file that lacks names (`model.params.
    load_params`; the command line's --base), named in the report.
    Returns (grid table, full tidy table, the `run.RideRecord`). Diverged rows are kept,
    their values NaN and flagged `diverged` (the table, the figure, the report).
    """
    source = params_lib.load_params(spec["params"], base)
    spec = dict(spec, params=source.label())
    base = source.params.to_array()
    points = grid_points(spec["grid"])
    thetas = np.tile(base, (len(points), 1))
    for name in points.columns:
        if name in SEAT_PARAMS:
            thetas[:, names.PARAM_INDEX[name]] = points[name].to_numpy()
    speeds = sorted(set(points["speed"])) if "speed" in points else [None]
    rides = [ride_of(spec, v) for v in speeds]
    which = (np.array([speeds.index(v) for v in points["speed"]]) if "speed" in points
             else np.zeros(len(points), dtype=int))
    sim = spec["simulation"]
    config = rollout.SimConfig(timestep=float(sim.get("timestep", 1e-3)),
                               sample_rate=float(sim.get("sample_rate", 100.0)),
                               settle_time=float(sim.get("settle_time", 3.0)),
                               chunk_size=len(points))
    stability.check_timestep(config.timestep, base, f"the base set {source.label()!r}",
                             key="simulation.timestep")
    record = run_lib.simulate_rides(thetas, rides, which, sim.get("backend", "auto"), config)
    synthetic = all(getattr(r, "synthetic", True) for r in rides)
    tidy = []
    for i in range(len(points)):
        tidy += run_lib.response_rows(record, i, source=spec["name"], skip=spec["skip"],
                                      method=spec["method"], tau=spec["tau"],
                                      synthetic=synthetic)
    tidy = pd.DataFrame(tidy)
    m = spec["metric"]
    sel = tidy[(tidy.location == m["location"]) & (tidy.axis == m["axis"])
               & (tidy.metric == m["metric"])]
    if sel.empty:
        raise ValueError(f"metric {m} is not in the table (locations seat, head, trunk, "
                         f"pelvis; metrics rms, vdv, mtvv, vtv_comfort (axis xyz), ...)")
    label = f"{m['location']} {m['axis']} {m['metric']} ({sel.unit.iloc[0]})"
    grid = points.copy()
    grid["sim"] = np.arange(len(points))
    grid["diverged"] = record.diverged
    value = sel.set_index("sim").value
    grid["value"] = np.where(record.diverged, np.nan, value.reindex(grid.sim).to_numpy())
    grid["metric"] = label
    out.mkdir(parents=True, exist_ok=True)
    grid.to_csv(out / "sweep.csv", index=False)
    tidy.to_csv(out / "comfort.csv", index=False)
    tag = " (SYNTHETIC)" if synthetic else ""
    fig = plots.sweep_figure(grid, list(points.columns), "value", label,
                             title=f"{spec['name']}: {label}{tag}")
    fig.savefig(out / "sweep.png", dpi=120)
    _report(spec, grid, label, record, out, synthetic)
    return grid, tidy, record


def _report(spec, grid, label, record, out: Path, synthetic: bool) -> None:
    best = grid.loc[grid.value.idxmin()] if grid.value.notna().any() else None
    lines = [f"# Comfort sweep `{spec['name']}`" + (" (SYNTHETIC)" if synthetic else ""), "",
             f"Base parameters `{spec['params']}`; ride {spec['ride']}; metrics after the "
             f"first {spec['skip']:g} s; backend {record.backend}, {len(grid)} rows in one "
             f"batch. Metric: **{label}** (ISO 2631-1 seat-surface weighting applied at the "
             "body; docs/comfort.md).", "", "![sweep](sweep.png)", "",
             table.markdown_table(grid.drop(columns=["metric"])), ""]
    if best is not None:
        where = ", ".join(f"{k} = {best[k]:g}" for k in spec["grid"])
        lines += [f"Smallest {label}: {best.value:.4g} at {where}.", ""]
    if grid.diverged.any():
        lines += [f"{int(grid.diverged.sum())} row(s) diverged (value left empty).", ""]
    (out / "report.md").write_text("\n".join(lines))


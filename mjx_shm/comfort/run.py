"""The tuned model driven by a combined three-axis ride, and the comfort table of its response.

`simulate_rides(thetas, rides, which, backend)` settles each parameter set on the seat and
shakes the platform with its ride (x, y, z at once; `simulate.physics.signal.translation`),
all rows in one batch of the chosen backend. `response_rows` turns one row's record into the
tidy ISO 2631-1 table of `comfort.table.location_rows`: the platform as the seat, and head,
trunk and pelvis, each acceleration the central second difference of the recorded positions.
`ride_comfort` is `mjx-shm comfort --params`: one parameter set on one ride, with its table,
figures and report.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_shm.comfort import plots, ride, table
from mjx_shm.model import names, params as params_lib
from mjx_shm.model.names import DOFS, RESPONSE_SEGMENTS
from mjx_shm.simulate import backend as backend_lib
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import divergence, stability

_log = logging.getLogger(__name__)

BACKENDS = names.BACKENDS


@dataclasses.dataclass(frozen=True)
class RideRecord:
    """What a batch of ride simulations recorded.

    Attributes:
      time: (T,) s at the recorded samples (`SimConfig.sample_rate`).
      platform: (S, T, 3) platform displacement (m) of each ride, x, y, z.
      segments: (N, T, 3, 6) head/trunk/pelvis x (x, y, z, roll, pitch, yaw), m and rad from
        the settled pose (`rollout.Responses`).
      which: (N,) the ride of each row.
      diverged: (N,) bool; a diverged row's segments are NaN.
      settle_time: (N,) s.
      backend: the backend that ran.
      reasons: N one-line reasons, None where a row is valid (`divergence.judge`).
    """

    time: np.ndarray
    platform: np.ndarray
    segments: np.ndarray
    which: np.ndarray
    diverged: np.ndarray
    settle_time: np.ndarray
    backend: str
    reasons: tuple = ()


def resolve(backend: str) -> str:
    """The backend `backend` stands for here (`simulate.backend.resolve_backend`)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}: use {', '.join(BACKENDS)}")
    return backend_lib.resolve_backend(backend)


def simulate_rides(thetas, rides, which=None, backend: str = "auto",
                   config: rollout.SimConfig | None = None) -> RideRecord:
    """Settles and shakes every row, row i with rides[which[i]], as one batch.

    Args:
      thetas: (N, 32) parameter sets (`names.PARAM_NAMES` order).
      rides: signals of one length that `signal.translation` reads (`comfort.ride.RideSignal`,
        `signal.PlatformSignal`), sampled at `config.timestep`.
      which: (N,) ride of each row (default: all rows ride 0).
      backend: `names.BACKENDS`, made by `simulate.backend.make_backend` (auto: the fused
        kernel on one GPU, the native C backend on a CPU; docs/simulation.md, "Backends").
      config: simulation settings (default: `SimConfig()` with the chunk the batch size).
    """
    thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
    n = thetas.shape[0]
    which = np.zeros(n, dtype=int) if which is None else np.asarray(which, dtype=int)
    config = config or rollout.SimConfig(chunk_size=n)
    which = rollout.check_rows(rides, which)
    if abs(rides[0].dt - config.timestep) > 1e-12:
        raise ValueError(f"the rides are sampled at {rides[0].dt} s, the simulation steps "
                         f"{config.timestep} s")
    resolve(backend)
    sim = backend_lib.make_backend(backend, config)
    try:
        segs, div, t_settle, _ = sim.simulate(thetas, rides, which)
    finally:
        sim.close()
    name = sim.name
    time, _ = rollout.signal_record(rides[0], config.substeps)
    sub = config.substeps
    disp, _ = rollout.stacked_translation(rides)                            # (S, T_steps, 3)
    platform = disp[:, sub - 1:len(time) * sub:sub]                         # (S, T, 3)
    segs = np.asarray(segs)
    # the backend's flags and the response checks of the sweeps (divergence.judge), against
    # the largest platform motion of the batch
    div, reasons = divergence.judge(div, segs, platform, float(time[1] - time[0]))
    for i in np.flatnonzero(div)[:5]:
        _log.warning("diverged: ride row %d of %d: %s", i + 1, n, reasons[i])
    segs = divergence.blank(segs, div)                      # a diverged row's responses: NaN
    return RideRecord(time=time, platform=platform, segments=segs, which=which, diverged=div,
                      settle_time=np.asarray(t_settle), backend=name, reasons=tuple(reasons))


def response_accelerations(record: RideRecord, row: int) -> dict[str, dict[str, np.ndarray]]:
    """location -> axis -> acceleration (T - 2,) of one row: "seat" (the platform, x, y, z)
    and head, trunk, pelvis (x, y, z in m/s^2, roll, pitch, yaw in rad/s^2), by the central
    second difference of the recorded positions (`table.second_difference`)."""
    fs = sample_rate(record)
    plat = record.platform[record.which[row]]
    out = {"seat": {ax: table.second_difference(plat[:, i], fs) for i, ax in enumerate("xyz")}}
    for s, seg in enumerate(RESPONSE_SEGMENTS):
        out[seg] = {dof: table.second_difference(record.segments[row, :, s, d], fs)
                    for d, dof in enumerate(DOFS)}
    return out


def sample_rate(record: RideRecord) -> float:
    return 1.0 / float(record.time[1] - record.time[0])


def response_rows(record: RideRecord, row: int, *, source: str, skip: float = 0.0,
                  method: str = "fft", tau: float = 1.0, synthetic: bool = True) -> list[dict]:
    """The tidy ISO 2631-1 rows (`table.location_rows`) of one row of `record`, at the
    seat (platform) and at head, trunk and pelvis, over the record after its first `skip` s
    (the ramp-in and the body's transient). A diverged row's rows are NaN, flagged
    diverged (`table.location_rows`)."""
    fs = sample_rate(record)
    first = int(round(skip * fs))
    rows: list[dict] = []
    for loc, acc in response_accelerations(record, row).items():
        rows += table.location_rows(loc, {ax: a[first:] for ax, a in acc.items()}, fs,
                                    method=method, tau=tau, source=source, sim=row,
                                    synthetic=synthetic,
                                    diverged=bool(record.diverged[row]) and loc != "seat")
    return rows


def model_ride(*, road: str | None = None, speed: float = 80.0, duration: float = 40.0,
               seed: int = 0, file: Path | None = None, dt: float = 1e-3):
    """The ride that moves the model's platform: the seat frame under the cushion.

    A synthetic road ride is taken without the seat transmissibility (`seat=None`): the
    model's own seat contact (Sp, Ds, ...) is the cushion. A file is integrated as
    `ride.ride_from_file` does, ramped in over 1 s so that the platform starts at rest.
    """
    if file is not None:
        return ride.ride_from_file(file, dt, fade_in=1.0)
    return ride.synthetic_ride(road, speed, duration, dt, seed, seat=None)


def ride_comfort(params: str, out: Path, *, road: str | None = None, speed: float = 80.0,
                 duration: float = 40.0, seed: int = 0, file: Path | None = None,
                 backend: str = "auto", skip: float = 2.0, method: str = "fft",
                 tau: float = 1.0, base: str | None = None, keep_diverged: bool = False
                 ) -> tuple[pd.DataFrame, RideRecord, str | None]:
    """`mjx-shm comfort --params`: the set `params` (bundled name or a YAML file of all 32
    values, or one `base` completes: `model.params.load_params`) driven by a ride (`file`, or
    the SYNTHETIC road ride of `road`, `speed`, `duration`, `seed`; see `model_ride`),
    simulated by `backend`, and its comfort table (comfort.parquet, comfort.csv), ride
    (ride.csv), figures and report.md written into `out`.

    A time step beyond the set's stability limit (`stability.check_timestep`) and a diverged
    simulation are refused (ValueError, nothing written) unless `keep_diverged`: then the
    rows are NaN, flagged diverged. Returns the table, the record (whose `diverged` and
    `reasons` say whether the numbers mean anything) and the step limit's warning (None
    where the step is stable)."""
    r = model_ride(road=road, speed=speed, duration=duration, seed=seed, file=file)
    if road is not None:
        source = f"SYNTHETIC road {road} {speed:g} km/h seed {seed}"
    else:
        source = file.name
    loaded = params_lib.load_params(params, base)
    theta = loaded.params.to_array()
    config = rollout.SimConfig(chunk_size=1)
    warning = stability.step_warning(config.timestep, theta, repr(loaded.label()),
                                     keep_diverged, key="the simulation's timestep")
    record = simulate_rides(theta[None], [r], None, backend, config)
    diverged = bool(record.diverged[0])
    if diverged and not keep_diverged:
        raise ValueError(divergence.diverged_refusal(
            f"the ride simulation of {loaded.label()!r}", {"": record.reasons[0]}))
    rows = response_rows(record, 0, source=source, skip=skip, method=method, tau=tau,
                         synthetic=True)
    df = pd.DataFrame(rows, columns=list(table.TABLE_COLUMNS))
    meta = {"standard": "ISO 2631-1:1997", "method": method, "tau_s": f"{tau:g}",
            "synthetic": "true", **loaded.meta(), "ride": source,
            "backend": record.backend, "skip_s": f"{skip:g}",
            "diverged": str(diverged).lower()}
    out.mkdir(parents=True, exist_ok=True)
    table.write_table(df, out / "comfort.parquet", meta)
    df.to_csv(out / "comfort.csv", index=False)
    table.write_ride(r, out / "ride.csv")
    fs = sample_rate(record)
    first = int(round(skip * fs))
    acc = {loc: {ax: a[first:] for ax, a in d.items()}
           for loc, d in response_accelerations(record, 0).items()}
    title = f"{loaded.label()}, {source}" + (
        "\nDIVERGED: no valid response (NaN)" if diverged else "")
    figures = {"spectra.png": plots.spectra_figure(acc, fs, title=title, method=method),
               "running_rms.png": plots.running_rms_figure(acc, fs, tau=tau, title=title,
                                                           method=method),
               "comfort_bands.png": plots.comfort_band_figure(df, title=title)}
    for name, fig in figures.items():
        fig.savefig(out / name, dpi=120)
    (out / "report.md").write_text(model_report(df, meta, list(figures)))
    return df, record, warning


def model_report(df: pd.DataFrame, meta: dict[str, str], figures: list[str]) -> str:
    """A short markdown report: inputs, per-location key metrics, the figures."""
    rows = []
    for loc, g in df.groupby("location", sort=False):
        get = lambda ax, m: g[(g.axis == ax) & (g.metric == m)]  # noqa: E731
        row = {"location": loc}
        for ax in table.TRANSLATIONS:
            v = get(ax, "rms")
            row[f"a_w {ax} (m/s^2)"] = float(v.value.iloc[0]) if len(v) else math.nan
        vtv, vdv, band = get("xyz", "vtv_comfort"), get("z", "vdv"), get("xyz", "comfort_band")
        row["a_v (m/s^2)"] = float(vtv.value.iloc[0]) if len(vtv) else math.nan
        row["VDV z (m/s^1.75)"] = float(vdv.value.iloc[0]) if len(vdv) else math.nan
        row["Annex C"] = band.text.iloc[0] if len(band) else ""
        rows.append(row)
    base = (f" (completed from `{meta['params_base']}`: {meta['params_from_base']})"
            if meta.get("params_base") else "")
    lines = ["# Motion comfort (SYNTHETIC model output)", "",
             f"Parameters `{meta['params']}`{base}; ride: {meta['ride']}; backend "
             f"{meta['backend']}; the first {meta['skip_s']} s left out; weighting by "
             f"{meta['method']}. The seat is the platform (the seat frame under the model's "
             "cushion contact); head, trunk and pelvis take the seat-surface weightings and "
             "k-factors, an index beyond the standard (docs/comfort.md).", "",
             table.markdown_table(pd.DataFrame(rows)), "",
             "Every metric per axis and location: `comfort.csv` / `comfort.parquet`.", ""]
    if meta.get("diverged") == "true":
        lines += ["**The simulation diverged: these numbers are not a valid model output.**",
                  ""]
    lines += [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"

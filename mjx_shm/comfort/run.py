"""The tuned model driven by a combined three-axis ride, and the comfort table of its response.

`simulate_rides(thetas, rides, which, backend)` settles each parameter set on the seat and
shakes the platform with its ride (x, y, z at once; `simulate.physics.signal.translation`), all rows
in one batch of the chosen backend. `response_rows` turns one row's record into the tidy
ISO 2631-1 table of `comfort.commands.location_rows`: the platform as the seat, and head,
trunk and pelvis, each acceleration the central second difference of the recorded positions.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from mjx_shm.model import names
from mjx_shm.simulate import backend as backend_lib
from mjx_shm.simulate.engines import rollout
from mjx_shm.simulate.physics import divergence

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
      diverged: (N,) bool.
      settle_time: (N,) s.
      backend: the backend that ran.
    """

    time: np.ndarray
    platform: np.ndarray
    segments: np.ndarray
    which: np.ndarray
    diverged: np.ndarray
    settle_time: np.ndarray
    backend: str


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
    return RideRecord(time=time, platform=platform, segments=segs, which=which, diverged=div,
                      settle_time=np.asarray(t_settle), backend=name)


def response_accelerations(record: RideRecord, row: int) -> dict[str, dict[str, np.ndarray]]:
    """location -> axis -> acceleration (T - 2,) of one row: "seat" (the platform, x, y, z)
    and head, trunk, pelvis (x, y, z in m/s^2, roll, pitch, yaw in rad/s^2), by the central
    second difference of the recorded positions (`commands.second_difference`)."""
    from mjx_shm.comfort.commands import second_difference
    from mjx_shm.model.names import DOFS, RESPONSE_SEGMENTS

    fs = sample_rate(record)
    plat = record.platform[record.which[row]]
    out = {"seat": {ax: second_difference(plat[:, i], fs) for i, ax in enumerate("xyz")}}
    for s, seg in enumerate(RESPONSE_SEGMENTS):
        out[seg] = {dof: second_difference(record.segments[row, :, s, d], fs)
                    for d, dof in enumerate(DOFS)}
    return out


def sample_rate(record: RideRecord) -> float:
    return 1.0 / float(record.time[1] - record.time[0])


def response_rows(record: RideRecord, row: int, *, source: str, skip: float = 0.0,
                  method: str = "fft", tau: float = 1.0, synthetic: bool = True) -> list[dict]:
    """The tidy ISO 2631-1 rows (`commands.location_rows`) of one row of `record`, at the
    seat (platform) and at head, trunk and pelvis, over the record after its first `skip` s
    (the ramp-in and the body's transient)."""
    from mjx_shm.comfort.commands import location_rows

    fs = sample_rate(record)
    first = int(round(skip * fs))
    rows: list[dict] = []
    for loc, acc in response_accelerations(record, row).items():
        rows += location_rows(loc, {ax: a[first:] for ax, a in acc.items()}, fs,
                              method=method, tau=tau, source=source, sim=row,
                              synthetic=synthetic)
    return rows

"""Combined three-axis seat motion: a measured seat-acceleration file or a SYNTHETIC road ride.

`RideSignal` holds the seat (platform) translation along x, y, z at once, sampled at the
physics time step, with acceleration, velocity and displacement exactly consistent, built
the way `mjx_shm.simulate.physics.signal` builds its single-axis signals (frequency-domain
integration, optional integrated-raised-cosine ramp-in). `RideSignal.axis_signal("z")` is the
single-axis `PlatformSignal` of one column, so today's one-axis simulators can already run
any one axis of a ride; feeding all three at once needs the simulator change described in
docs/comfort.md ("What the simulators need").

Sources:
- `read_acceleration_file` / `ride_from_file`: CSV or parquet with a time column (s) and any
  of ax, ay, az (m/s^2).
- `synthetic_ride`: an ISO 8608:2016 road class A-H displacement PSD on two wheel tracks,
  driven at a constant speed through a linear 7-DOF full-car model (heave, roll, pitch, four
  wheels) and a vertical seat transmissibility, as a random-phase multisine with a fixed
  seed. Labelled SYNTHETIC in `synthetic` and `meta`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import numpy as np
import pandas as pd

from mjx_shm.simulate.physics.signal import PlatformSignal, integrate_spectrum, ramp_in

AXES: tuple[str, ...] = ("x", "y", "z")
ACC_COLUMNS: dict[str, str] = {"x": "ax", "y": "ay", "z": "az"}
# Column names taken for angular seat motion (roll/pitch/yaw, or a rotation axis): warned
# about and ignored, since the platform only translates.
ANGULAR_HINTS = ("roll", "pitch", "yaw", "ang", "omega", "arx", "ary", "arz", "wx", "wy", "wz")
BAND_HI = 12.0   # Hz: the thesis's excitation band; a record must be sampled at >= 2x this
_GRID_TOL = 1e-6


@dataclasses.dataclass(frozen=True, eq=False)
class RideSignal:
    """Seat (platform) translation along x, y and z at once.

    Attributes:
      time: (T,) s, i * dt from 0.
      acceleration, velocity, displacement: (T, 3) m/s^2, m/s, m; columns x (forward),
        y (left), z (up), world frame. Axes the source does not give are zero.
      dt: sample spacing (s), the physics time step.
      synthetic: True for a model-made ride (never mistaken for measured data).
      axes: the axes the source gave (the others are zero-filled).
      meta: what built it.
    """

    time: np.ndarray
    acceleration: np.ndarray
    velocity: np.ndarray
    displacement: np.ndarray
    dt: float
    synthetic: bool
    axes: tuple[str, ...] = AXES
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        t = np.array(self.time, dtype=np.float64)
        if t.ndim != 1:
            raise ValueError(f"time must have shape (T,), got {t.shape}")
        t.setflags(write=False)
        object.__setattr__(self, "time", t)
        for name in ("acceleration", "velocity", "displacement"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.shape != (t.shape[0], 3):
                raise ValueError(f"{name} must have shape ({t.shape[0]}, 3), got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if not self.dt > 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        bad = [a for a in self.axes if a not in AXES]
        if bad:
            raise ValueError(f"unknown axes {bad}; valid: {AXES}")
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "synthetic", bool(self.synthetic))

    @property
    def n_samples(self) -> int:
        return self.time.shape[0]

    def axis_signal(self, axis: str) -> PlatformSignal:
        """The single-axis `PlatformSignal` of one column (for today's one-axis simulators)."""
        i = AXES.index(axis)
        return PlatformSignal(time=self.time, acceleration=self.acceleration[:, i],
                              velocity=self.velocity[:, i],
                              displacement=self.displacement[:, i], dt=self.dt, axis=axis,
                              meta={**self.meta, "from_ride_axis": axis,
                                    "synthetic": self.synthetic})


# ---- measured files -------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class AccelerationRecord:
    """A checked seat-acceleration file as read: time (N,) s and the axes present."""

    path: str
    time: np.ndarray
    acceleration: dict[str, np.ndarray]   # axis -> (N,) m/s^2
    fs: float                             # median sampling rate (Hz)
    uniform: bool                         # spacing uniform within 1e-6 relative
    synthetic: bool = False


def read_acceleration_file(path: str | os.PathLike, *, time_column: str = "time",
                           columns: dict[str, str] | None = None,
                           band_hi: float = BAND_HI) -> AccelerationRecord:
    """Reads and checks a CSV or parquet file of time (s) and any of ax, ay, az (m/s^2).

    Raises:
      FileNotFoundError: no such file.
      ValueError, with the file's path and, where it applies, the column and line/row: an
        unsupported suffix; a missing time column; none of the acceleration columns; empty,
        non-numeric or non-finite values; time not increasing (unsorted) or a repeated time
        stamp; fewer than 2 samples; a median sampling rate below 2 * band_hi.
    A parquet file whose schema metadata says synthetic = "true", or a CSV file whose
    `synthetic` column is "true" throughout, is flagged synthetic.
    """
    path = os.fspath(path)
    columns = dict(ACC_COLUMNS if columns is None else columns)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    suffix = os.path.splitext(path)[1].lower()
    synthetic = False
    if suffix == ".csv":
        try:
            table = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not a readable CSV file ({err})") from err
        table.columns = [str(c).strip() for c in table.columns]
        if "synthetic" in table.columns:   # the CSV form of the label (write_ride)
            synthetic = bool(table["synthetic"].str.strip().str.lower().eq("true").all())
        first_line = 2   # data row i is line i + 2 (line 1 is the header)
        where = "line"
    elif suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            pt = pq.read_table(path)
        except pa.ArrowInvalid as err:
            raise ValueError(f"{path}: not a readable parquet file ({err})") from err
        meta = pt.schema.metadata or {}
        synthetic = meta.get(b"synthetic", b"false").decode().lower() == "true"
        table = pt.to_pandas()
        first_line = 0
        where = "row"
    else:
        raise ValueError(f"{path}: unsupported file type {suffix!r}; use .csv or .parquet")
    if time_column not in table.columns:
        raise ValueError(f"{path}: missing time column {time_column!r}; found "
                         f"{list(table.columns)}")
    present = {ax: col for ax, col in columns.items() if col in table.columns}
    angular = [c for c in table.columns if any(k in str(c).lower() for k in ANGULAR_HINTS)]
    if angular:
        warnings.warn(f"{path}: column(s) {angular} ignored: the model's platform translates "
                      "only (x, y, z); seat rotations are not simulated (docs/comfort.md)",
                      stacklevel=2)
    if not present:
        raise ValueError(f"{path}: none of the acceleration columns {list(columns.values())} "
                         f"(m/s^2); found {list(table.columns)}")

    def numeric(col):
        raw = table[col]
        text = raw.astype(str).str.strip() if raw.dtype == object else raw
        values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"{path}: column {col!r} has {bad.size} missing, non-numeric or "
                             f"non-finite value(s), first {raw.iloc[i]!r} on {where} "
                             f"{i + first_line}")
        return values

    t = numeric(time_column)
    if t.shape[0] < 2:
        raise ValueError(f"{path}: need at least 2 samples, found {t.shape[0]}")
    step = np.diff(t)
    if np.any(step == 0):
        i = int(np.flatnonzero(step == 0)[0])
        raise ValueError(f"{path}: column {time_column!r} repeats the time {t[i]} s on "
                         f"{where}s {i + first_line} and {i + 1 + first_line}")
    if np.any(step < 0):
        i = int(np.flatnonzero(step < 0)[0])
        raise ValueError(f"{path}: column {time_column!r} is not sorted: {t[i + 1]} s on "
                         f"{where} {i + 1 + first_line} follows {t[i]} s")
    acc = {ax: numeric(col) for ax, col in present.items()}
    fs = 1.0 / float(np.median(step))
    if fs < 2 * band_hi:
        raise ValueError(f"{path}: sampled at {fs:.6g} Hz (column {time_column!r}), below "
                         f"2 x the {band_hi:g} Hz band = {2 * band_hi:g} Hz")
    uniform = bool(np.ptp(step) <= _GRID_TOL * np.median(step))
    return AccelerationRecord(path=path, time=t, acceleration=acc, fs=fs, uniform=uniform,
                              synthetic=synthetic)


def ride_from_file(path: str | os.PathLike, dt: float = 1e-3, *, f_hp: float = 0.05,
                   fade_in: float = 0.0, time_column: str = "time",
                   columns: dict[str, str] | None = None,
                   band_hi: float = BAND_HI) -> RideSignal:
    """A `RideSignal` from a seat-acceleration file, as `simulate.physics.signal.from_csv` builds a
    single axis: linear resampling onto t = i dt (`numpy.interp`), mean removed, Fourier
    components below `f_hp` zeroed, integrated in the frequency domain (A/(i w), -A/w^2, so
    x has no drift), optional ramp-in over `fade_in` s. The returned acceleration is the
    filtered one. Absent axes are zero. The FFT integration treats the record as periodic:
    see docs/signal.md ("Limitation") for records that do not start and end at rest.
    """
    rec = read_acceleration_file(path, time_column=time_column, columns=columns,
                                 band_hi=band_hi)
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    span = rec.time[-1] - rec.time[0]
    n = int(np.floor(span / dt + _GRID_TOL)) + 1
    if n < 2:
        raise ValueError(f"{rec.path}: record of {span} s is shorter than one step dt={dt}")
    if fade_in and not 0 < fade_in <= n * dt:
        raise ValueError(f"fade_in must be in [0, {n * dt}] s, got {fade_in}")
    time = np.arange(n) * dt
    freqs = np.fft.rfftfreq(n, dt)
    acc = np.zeros((n, 3))
    vel = np.zeros((n, 3))
    disp = np.zeros((n, 3))
    means = {}
    for ax, a_in in rec.acceleration.items():
        i = AXES.index(ax)
        a = np.interp(time, rec.time - rec.time[0], a_in)
        means[ax] = float(a.mean())
        spec = np.fft.rfft(a - a.mean())
        spec[freqs < f_hp] = 0.0
        a_f, v, x = integrate_spectrum(spec, n, dt)
        if fade_in:
            x, v, a_f = ramp_in(time, x, v, a_f, fade_in)
        acc[:, i], vel[:, i], disp[:, i] = a_f, v, x
    meta = dict(generator="ride_from_file", source=rec.path, input_fs=rec.fs,
                input_uniform=rec.uniform, n_input=int(rec.time.shape[0]),
                resample="linear interpolation (numpy.interp)", dt=float(dt),
                time_offset=float(rec.time[0]), mean_removed=means, f_hp=float(f_hp),
                fade_in=float(fade_in), synthetic=rec.synthetic)
    return RideSignal(time=time, acceleration=acc, velocity=vel, displacement=disp, dt=dt,
                      synthetic=rec.synthetic, axes=tuple(a for a in AXES
                                                          if a in rec.acceleration), meta=meta)


# ---- synthetic ride: ISO 8608 road, full car, seat --------------------------------------------

# ISO 8608:2016 road classes: geometric-mean displacement PSD at n0 = 0.1 cycle/m (m^3), waviness 2.
ROAD_CLASSES: dict[str, float] = {c: 16e-6 * 4 ** i for i, c in enumerate("ABCDEFGH")}
N0 = 0.1            # cycle/m
WAVINESS = 2.0
N_RANGE = (0.011, 2.83)   # cycle/m, the spatial band ISO 8608 classifies


def road_psd(n, road_class: str) -> np.ndarray:
    """ISO 8608 displacement PSD Gd(n) = Gd(n0) (n/n0)^-2 (m^3, i.e. m^2 per cycle/m)."""
    if road_class not in ROAD_CLASSES:
        raise ValueError(f"road class must be one of {''.join(ROAD_CLASSES)}, got {road_class!r}")
    return ROAD_CLASSES[road_class] * (np.asarray(n, dtype=np.float64) / N0) ** -WAVINESS


@dataclasses.dataclass(frozen=True)
class CarParams:
    """Linear full-car (7-DOF) model. Illustrative mid-size passenger-car values, not a
    particular vehicle: body bounce ~1.2 Hz, wheel hop ~11 Hz, damping ratio ~0.25.

    Geometry: front axle `a` ahead of the centre of mass (CM), rear axle `b` behind, track
    `track`; the seat reference point at (`seat_x`, `seat_y`, `seat_h`) from the CM
    (x forward, y left, z up: a left-hand-drive driver's seat slightly ahead of the CM and
    above it). Per wheel: suspension stiffness/damping k_f, c_f (front), k_r, c_r (rear),
    unsprung mass m_u, tyre stiffness k_t (tyre damping neglected).
    """

    m_body: float = 1200.0       # kg, sprung mass
    i_roll: float = 450.0        # kg m^2
    i_pitch: float = 1800.0      # kg m^2
    a: float = 1.2               # m
    b: float = 1.5               # m
    track: float = 1.5           # m
    k_f: float = 22e3            # N/m per wheel
    k_r: float = 20e3
    c_f: float = 1.5e3           # N s/m per wheel
    c_r: float = 1.4e3
    m_u: float = 40.0            # kg per wheel
    k_t: float = 200e3           # N/m per wheel
    seat_x: float = 0.2          # m
    seat_y: float = 0.37
    seat_h: float = 0.25


@dataclasses.dataclass(frozen=True)
class SeatParams:
    """Vertical seat transmissibility, a base-excited single-degree-of-freedom system,
    T(s) = (2 zeta wn s + wn^2) / (s^2 + 2 zeta wn s + wn^2): an illustrative car seat with
    its resonance at `f_n` (Hz) and damping ratio `zeta` (peak transmissibility ~2)."""

    f_n: float = 4.0
    zeta: float = 0.3

    def transmissibility(self, freqs_hz) -> np.ndarray:
        s = 2j * math.pi * np.asarray(freqs_hz, dtype=np.float64)
        wn = 2 * math.pi * self.f_n
        return (2 * self.zeta * wn * s + wn * wn) / (s * s + 2 * self.zeta * wn * s + wn * wn)


def _wheels(car: CarParams):
    """(x_i, y_i, k_i, c_i) of wheels FL, FR, RL, RR relative to the CM."""
    h = car.track / 2
    return ((car.a, h, car.k_f, car.c_f), (car.a, -h, car.k_f, car.c_f),
            (-car.b, h, car.k_r, car.c_r), (-car.b, -h, car.k_r, car.c_r))


def car_matrices(car: CarParams):
    """M, C, K (7x7) and the road input matrix B (7x4) of q = [z, roll, pitch, u_FL, u_FR,
    u_RL, u_RR]: M q'' + C q' + K q = B r, r the road heights under the four wheels.

    Body point above wheel i: z + y_i roll - x_i pitch (pitch positive nose down, about +y).
    """
    m = np.diag([car.m_body, car.i_roll, car.i_pitch] + [car.m_u] * 4)
    k = np.zeros((7, 7))
    c = np.zeros((7, 7))
    bmat = np.zeros((7, 4))
    for i, (x_i, y_i, k_i, c_i) in enumerate(_wheels(car)):
        g = np.zeros(7)
        g[:3] = (1.0, y_i, -x_i)
        g[3 + i] = -1.0                     # spring extension: body point - wheel
        k += k_i * np.outer(g, g)
        c += c_i * np.outer(g, g)
        k[3 + i, 3 + i] += car.k_t
        bmat[3 + i, i] = car.k_t
    return m, c, k, bmat


def car_response(freqs_hz, car: CarParams) -> np.ndarray:
    """(F, 7, 4) complex displacement response of q to unit road heights r (per wheel)."""
    m, c, k, bmat = car_matrices(car)
    w = 2 * math.pi * np.asarray(freqs_hz, dtype=np.float64)
    dyn = -(w ** 2)[:, None, None] * m + 1j * w[:, None, None] * c + k
    return np.linalg.solve(dyn, np.broadcast_to(bmat.astype(complex), (w.shape[0], 7, 4)))


def seat_point_matrix(car: CarParams) -> np.ndarray:
    """(3, 7): seat-point translation (x, y, z) from q, small angles, rotation about the CM:
    x = h pitch, y = -h roll, z = z + y_s roll - x_s pitch."""
    s = np.zeros((3, 7))
    s[0, 2] = car.seat_h
    s[1, 1] = -car.seat_h
    s[2, :3] = (1.0, car.seat_y, -car.seat_x)
    return s


def synthetic_ride(road_class: str = "C", speed_kmh: float = 80.0, duration: float = 40.0,
                   dt: float = 1e-3, seed: int = 0, *, car: CarParams | None = None,
                   seat: SeatParams | None = SeatParams(), f_hi: float = 30.0,
                   fade_in: float = 1.0) -> RideSignal:
    """SYNTHETIC seat motion of a car driven at constant speed over an ISO 8608 road.

    Road: two wheel tracks (left, right), independent random-phase multisines with the class's
    PSD, lines at every multiple of 1/duration between max(1/duration, 0.011 v) and
    min(f_hi, 2.83 v) Hz (v in m/s; ISO 8608's band 0.011-2.83 cycle/m), each line's amplitude
    sqrt(2 Gd(f) df) with Gd(f) = Gd(n = f/v)/v; phases from `numpy.random.default_rng(seed)`.
    The rear wheels see the front wheels' track L/v later (L = a + b).
    Car: `car_response`; seat point: `seat_point_matrix`; the vertical seat transmissibility
    `seat` multiplies z (None: the floor's motion, e.g. for a simulator whose contact already
    models the cushion). x and y come from body pitch and roll only (no tyre longitudinal or
    lateral forces, no gravity component of the tilt): they underestimate what an
    accelerometer on a real seat reads.
    Acceleration, velocity and displacement are the exact lines' sums (inverse real FFT), with
    the same ramp-in over `fade_in` s as `simulate.physics.signal.random_vibration`.
    """
    car = CarParams() if car is None else car
    if not speed_kmh > 0:
        raise ValueError(f"speed must be positive, got {speed_kmh} km/h")
    v = speed_kmh / 3.6
    n = int(round(duration / dt))
    if n < 2 or abs(n * dt - duration) > _GRID_TOL * dt:
        raise ValueError(f"duration={duration} s must be a whole number (>= 2) of steps dt={dt}")
    period = n * dt
    f_lo, f_top = max(1.0 / period, N_RANGE[0] * v), min(f_hi, N_RANGE[1] * v, 0.4 / dt)
    k = np.arange(int(math.ceil(f_lo * period - 1e-9)), int(math.floor(f_top * period + 1e-9)) + 1)
    k = k[k >= 1]
    if k.size == 0:
        raise ValueError(f"no line between {f_lo} and {f_top} Hz for duration {period} s")
    f = k / period
    df = 1.0 / period
    amp = np.sqrt(2.0 * road_psd(f / v, road_class) / v * df)            # (F,) m
    rng = np.random.default_rng(seed)
    left = amp * np.exp(1j * rng.uniform(0, 2 * math.pi, f.shape[0]))
    right = amp * np.exp(1j * rng.uniform(0, 2 * math.pi, f.shape[0]))
    delay = np.exp(-2j * math.pi * f * (car.a + car.b) / v)
    road = np.stack([left, right, left * delay, right * delay], axis=-1)  # (F, 4) FL FR RL RR
    q = np.einsum("fij,fj->fi", car_response(f, car), road)              # (F, 7)
    x_seat = q @ seat_point_matrix(car).T                                # (F, 3) m
    if seat is not None:
        x_seat[:, 2] *= seat.transmissibility(f)
    time = np.arange(n) * dt
    acc = np.zeros((n, 3))
    vel = np.zeros((n, 3))
    disp = np.zeros((n, 3))
    w = 2 * math.pi * f
    for i in range(3):
        spec = np.zeros(n // 2 + 1, dtype=np.complex128)
        spec[k] = 0.5 * n * (-(w ** 2)) * x_seat[:, i]                   # rfft of acceleration
        a_i, v_i, x_i = integrate_spectrum(spec, n, dt)
        x_i, v_i, a_i = ramp_in(time, x_i, v_i, a_i, fade_in)
        acc[:, i], vel[:, i], disp[:, i] = a_i, v_i, x_i
    meta = dict(generator="synthetic_ride", synthetic=True, road_class=road_class,
                gd_n0_m3=ROAD_CLASSES[road_class], n0=N0, waviness=WAVINESS,
                speed_kmh=float(speed_kmh), duration=period, dt=float(dt), seed=int(seed),
                f_first=float(f[0]), f_last=float(f[-1]), n_lines=int(f.shape[0]),
                fade_in=float(fade_in), tracks="left/right independent",
                car=dataclasses.asdict(car),
                seat=None if seat is None else dataclasses.asdict(seat),
                road_rms_m=float(np.sqrt(np.sum(amp ** 2) / 2)))
    return RideSignal(time=time, acceleration=acc, velocity=vel, displacement=disp, dt=dt,
                      synthetic=True, axes=AXES, meta=meta)

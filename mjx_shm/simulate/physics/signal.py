"""Seat (platform) motion: the thesis's random vibration, or a measured record.

Section 2.7 of the thesis shakes the seat with random vibration of 0.3 m/s^2 rms over
0.1-12 Hz, one axis at a time, shown over 0-40 s as acceleration, velocity and displacement
(Figs 2.7-2.15). It does not say how that signal was made, so `random_vibration` builds a
random-phase multisine with that band and rms. `from_csv` loads a measured acceleration record
instead. Both return a `PlatformSignal` sampled at the physics time step, along one axis.
A `PlatformSignal` may also carry (T, 3) arrays, the platform moving along x, y and z at once
(`comfort.ride.RideSignal` is another such signal); `translation` gives every simulator the
(T, 3) displacement and velocity of either kind.

Signals are NumPy (float64) and built once: they are static inputs of the jitted simulation.

Layer: physics (`simulate.physics`): imports `mjx_shm.model` and other physics modules only.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np
import pandas as pd

AXES: tuple[str, ...] = ("x", "y", "z")

# A duration or time stamp within this fraction of a sample of the grid counts as on it.
_GRID_TOL = 1e-6


@dataclasses.dataclass(frozen=True, eq=False)
class PlatformSignal:
    """Platform motion along one axis, or along x, y and z at once, at the physics time step.

    All arrays are read-only float64 NumPy arrays, with `time[i] = i * dt`. Acceleration,
    velocity and displacement are exactly consistent: they are the same sum of sinusoids
    differentiated term by term.

    Attributes:
      time: (T,) s, starting at 0.
      acceleration: (T,) m/s^2 along `axis`, or (T, 3) along x, y, z (then axis is None).
      velocity: (T,) or (T, 3) m/s.
      displacement: (T,) or (T, 3) m, relative to the platform's rest position.
      dt: sample spacing (s), the physics time step.
      axis: "x", "y", "z" (world frame: forward, left, up) or None if not yet assigned (a
        (T,) signal) or not one axis (a (T, 3) signal).
      meta: what built the signal (generator, seed, band, scale, source file, ...).
    """

    time: np.ndarray
    acceleration: np.ndarray
    velocity: np.ndarray
    displacement: np.ndarray
    dt: float
    axis: str | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.axis is not None and self.axis not in AXES:
            raise ValueError(f"axis must be one of {AXES} or None, got {self.axis!r}")
        if not self.dt > 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        time = np.array(self.time, dtype=np.float64)  # a private copy
        if time.ndim != 1:
            raise ValueError(f"time must have shape (T,), got {time.shape}")
        shape = np.shape(self.displacement)
        if shape not in ((time.shape[0],), (time.shape[0], 3)):
            raise ValueError(f"displacement must have shape (T,) or (T, 3) with T = "
                             f"{time.shape[0]}, got {shape}")
        if len(shape) == 2 and self.axis is not None:
            raise ValueError(f"a (T, 3) signal moves along every axis: axis must be None, "
                             f"got {self.axis!r}")
        time.setflags(write=False)
        object.__setattr__(self, "time", time)
        for name in ("acceleration", "velocity", "displacement"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.shape != shape:
                raise ValueError(f"{name} must have shape {shape} like displacement, got "
                                 f"{arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "dt", float(self.dt))

    @property
    def n_samples(self) -> int:
        """Number of samples T."""
        return self.time.shape[0]

    def with_axis(self, axis: str) -> PlatformSignal:
        """Returns the same motion applied along `axis` ("x", "y" or "z")."""
        if self.displacement.ndim != 1:
            raise ValueError("with_axis: this signal already moves along x, y and z")
        return dataclasses.replace(self, axis=axis, meta=dict(self.meta))


def translation(sig) -> tuple[np.ndarray, np.ndarray]:
    """The platform's displacement and velocity along x, y, z: what every simulator reads.

    Args:
      sig: a `PlatformSignal` along one axis ((T,) arrays and `axis` set), a `PlatformSignal`
        with (T, 3) arrays, or any signal with (T, 3) `displacement` and `velocity` arrays
        (`comfort.ride.RideSignal`).

    Returns:
      displacement (T, 3) m and velocity (T, 3) m/s, float64, columns x (forward), y (left),
      z (up). A one-axis signal x(t) along unit vector e gives x(t) * e: the very products
      the simulators formed per step before they took combined motion, so a one-axis run is
      bit for bit what it was (-0.0 where x < 0 in the other columns included).

    Raises:
      ValueError: a one-axis signal without an axis, or arrays of another shape.
    """
    disp = np.asarray(sig.displacement, dtype=np.float64)
    vel = np.asarray(sig.velocity, dtype=np.float64)
    if disp.ndim == 1:
        axis = getattr(sig, "axis", None)
        if axis not in AXES:
            raise ValueError(f"translation: a one-axis signal needs axis x, y or z, got "
                             f"{axis!r} (PlatformSignal.with_axis)")
        unit = np.zeros(3)
        unit[AXES.index(axis)] = 1.0
        return disp[:, None] * unit, vel[:, None] * unit
    if disp.ndim != 2 or disp.shape[1] != 3 or vel.shape != disp.shape:
        raise ValueError(f"translation: displacement and velocity must be (T,) or (T, 3), "
                         f"got {disp.shape} and {vel.shape}")
    return disp, vel


# ---- random vibration (Sec 2.7) -------------------------------------------------------------

def random_vibration(duration: float = 40.0, dt: float = 1e-3, f_lo: float = 0.1,
                     f_hi: float = 12.0, rms: float = 0.3, seed: int = 0,
                     fade_in: float = 1.0, *, axis: str | None = None) -> PlatformSignal:
    """Random-phase multisine seat vibration with a flat acceleration spectrum over a band.

    The acceleration is a sum of equal-amplitude cosines at every multiple of 1/duration in
    [f_lo, f_hi], with phases drawn uniformly from [0, 2 pi) by
    `numpy.random.default_rng(seed)`. Velocity and displacement are the analytic integrals of
    each component (A/(i w), -A/w^2), so the three are exactly consistent and, being periodic
    with zero mean, free of drift. The sums are evaluated exactly on the grid with an inverse
    real FFT (every component is a DFT bin of the record).

    The platform starts at rest: the displacement is multiplied by a ramp w(t) rising from 0 to
    1 over `fade_in` seconds, and velocity and acceleration are its exact derivatives,
    v_w = w' x + w v and a_w = w'' x + 2 w' v + w a. The ramp is the integral of a raised
    cosine, w(s) = s - sin(2 pi s)/(2 pi) with s = t/fade_in: w, w' and w'' vanish at s = 0
    and w' and w'' vanish at s = 1, so x = v = a = 0 at t = 0 and the acceleration has no step
    at either end of the ramp. (A raised cosine on x itself, w = (1 - cos(pi s))/2, has
    w''(0) != 0 and would step the acceleration at t = 0 and t = fade_in.)

    Finally x, v and a are scaled together so that the acceleration rms over the whole record,
    ramp included, is exactly `rms`.

    Args:
      duration: record length (s); must be a whole number of time steps.
      dt: physics time step (s).
      f_lo: lowest excited frequency (Hz), > 0.
      f_hi: highest excited frequency (Hz), below the Nyquist frequency 1/(2 dt).
      rms: acceleration rms over the record (m/s^2).
      seed: seed of the phases; the same seed gives the same signal.
      fade_in: ramp length (s); 0 for none (the platform then starts moving).
      axis: excited axis, "x", "y" or "z" (None: assign later with `with_axis`).

    Returns:
      A `PlatformSignal` with T = duration/dt samples at t = 0, dt, ..., duration - dt. It is
      one period of the multisine: its DFT holds exactly the excited bins (without the ramp).
      `meta` holds the generator's arguments, `component_amplitude` (m/s^2, each cosine's
      amplitude after scaling), `n_components` and the excited `f_first`/`f_last` (Hz).
    """
    n = _n_samples(duration, dt)
    period = n * dt
    if not 0 < f_lo <= f_hi:
        raise ValueError(f"need 0 < f_lo <= f_hi, got f_lo={f_lo}, f_hi={f_hi}")
    if not f_hi < 0.5 / dt:
        raise ValueError(f"f_hi={f_hi} Hz must be below the Nyquist frequency {0.5 / dt} Hz")
    if not 0 <= fade_in <= period:
        raise ValueError(f"fade_in must be in [0, duration={period}], got {fade_in}")
    if not rms > 0:
        raise ValueError(f"rms must be positive, got {rms}")
    # Harmonic numbers k with f_lo <= k/period <= f_hi (tolerant of 0.1 * 40 = 4.000...01).
    k_lo = max(1, int(np.ceil(f_lo * period - 1e-9)))
    k_hi = int(np.floor(f_hi * period + 1e-9))
    if k_hi < k_lo:
        raise ValueError(f"no multiple of 1/duration = {1 / period} Hz lies in [{f_lo}, {f_hi}] Hz")
    k = np.arange(k_lo, k_hi + 1)
    phase = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, size=k.shape[0])

    # Unit-amplitude cos(w t + phase) is bin k of an n-point DFT with value (n/2) exp(i phase).
    spec = np.zeros(n // 2 + 1, dtype=np.complex128)
    spec[k] = 0.5 * n * np.exp(1j * phase)
    acc, vel, disp = integrate_spectrum(spec, n, dt)
    time = np.arange(n) * dt
    disp, vel, acc = ramp_in(time, disp, vel, acc, fade_in)

    scale = rms / np.sqrt(np.mean(acc * acc))
    meta = dict(generator="random_vibration", duration=period, dt=float(dt), f_lo=float(f_lo),
                f_hi=float(f_hi), rms=float(rms), seed=seed, fade_in=float(fade_in),
                fade="integrated raised cosine", component_amplitude=float(scale),
                n_components=int(k.shape[0]), f_first=float(k[0] / period),
                f_last=float(k[-1] / period))
    return PlatformSignal(time=time, acceleration=scale * acc, velocity=scale * vel,
                          displacement=scale * disp, dt=dt, axis=axis, meta=meta)


# ---- measured records ---------------------------------------------------------------------

def from_csv(path: str | os.PathLike, dt: float = 1e-3, axis: str | None = None, *,
             time_column: str = "time", acceleration_column: str = "acceleration",
             f_hp: float = 0.05, periodic: bool = False,
             fade_in: float = 0.0) -> PlatformSignal:
    """Loads a measured (time, acceleration) record and integrates it to platform motion.

    Steps, each reported in `meta`:
      1. Read the two columns (time in s, acceleration in m/s^2) and check them.
      2. Resample onto t = t0 + i dt, t <= t_end, by linear interpolation (`numpy.interp`;
         with `periodic`, onto one period N * dt_in, wrapping from the last sample to the
         first). Linear interpolation accepts uneven time stamps and needs no SciPy; it
         scales a component at f of a record sampled at fs by about sinc^2(f/fs) (1.2 % at
         12 Hz from 200 Hz data, 0.05 % from 1 kHz data). In displacement that error is
         about -a(t)/(12 fs^2) at every frequency: 2e-6 m for 0.6 m/s^2 peaks at 200 Hz.
         Records sampled faster than 1/dt alias; a warning says so.
      3. Remove the mean, then zero every Fourier component below `f_hp` (and the Nyquist
         bin), and integrate the rest in the frequency domain (A/(i w), -A/w^2). The returned
         acceleration is this filtered one, so a, v and x stay exactly consistent and x has
         no drift (zero mean, periodic).
      4. Optionally ramp in over `fade_in` s as `random_vibration` does, so the platform
         starts at rest (off by default: the data are used as measured).
    Time is shifted to start at 0 (the original start is `meta["time_offset"]`).

    FFT integration treats the record as one period of a periodic signal. It is exact for a
    record that starts and ends at rest (as shaker-table records do) or that is one period
    (pass `periodic=True`). Otherwise the ends' mismatch is not confined to the ends: removing
    the mean acceleration (v_end - v_start)/T adds a parabola, and closing the displacement
    adds a ramp, each of the order of the mismatch, across the whole record. `meta` gives
    the start state (`x0`, `v0`): the simulation takes the platform from rest at x = 0, so a
    non-zero start is a jump unless `fade_in` is used.

    Args:
      path: CSV file with a header row.
      dt: physics time step (s) to resample to.
      axis: excited axis, "x", "y" or "z", or None.
      time_column: name of the time column (s).
      acceleration_column: name of the acceleration column (m/s^2).
      f_hp: components below this frequency (Hz) are removed before integrating; 0 removes
        only the mean.
      periodic: the record is one period of a periodic signal (evenly sampled, the period a
        whole number of steps dt).
      fade_in: ramp length (s), 0 for none.

    Returns:
      A `PlatformSignal`.

    Raises:
      FileNotFoundError: the file does not exist.
      ValueError: a column is missing, holds missing or non-numeric values, the time is not
        strictly increasing, or there are fewer than 2 samples (on either grid). The message
        names the file.
    """
    path = os.fspath(path)
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if not f_hp >= 0:
        raise ValueError(f"f_hp must be >= 0, got {f_hp}")
    t_in, a_in = _read_record(path, time_column, acceleration_column)

    dt_in = np.diff(t_in)
    uniform = bool(np.ptp(dt_in) <= _GRID_TOL * np.median(dt_in))
    if np.median(dt_in) < dt * (1 - _GRID_TOL):
        warnings.warn(f"{path}: sampled at {1 / np.median(dt_in):.6g} Hz, faster than 1/dt = "
                      f"{1 / dt:.6g} Hz; content above {0.5 / dt:.6g} Hz aliases", stacklevel=2)
    if periodic:  # one period: the last sample is followed by the first, dt_in later
        if not uniform:
            raise ValueError(f"{path}: periodic=True needs evenly spaced time stamps")
        period = (t_in[-1] - t_in[0]) * t_in.shape[0] / (t_in.shape[0] - 1)
        n = int(round(period / dt))
        if abs(n * dt - period) > _GRID_TOL * period:
            raise ValueError(f"{path}: periodic=True needs the period {period} s to be a whole "
                             f"number of steps dt={dt}")
        interp = dict(period=period)
    else:
        span = t_in[-1] - t_in[0]
        n = int(np.floor(span / dt + _GRID_TOL)) + 1
        interp = {}
    if n < 2:
        raise ValueError(f"{path}: record of {t_in[-1] - t_in[0]} s is shorter than one time "
                         f"step dt={dt}")
    time = np.arange(n) * dt
    acc = np.interp(time, t_in - t_in[0], a_in, **interp)

    mean = float(np.mean(acc))
    spec = np.fft.rfft(acc - mean)
    freqs = np.fft.rfftfreq(n, dt)
    low = freqs < f_hp
    spec[low] = 0.0
    acc_f, vel, disp = integrate_spectrum(spec, n, dt)
    if fade_in:
        if not 0 < fade_in <= n * dt:
            raise ValueError(f"fade_in must be in [0, {n * dt}] s, got {fade_in}")
        disp, vel, acc_f = ramp_in(time, disp, vel, acc_f, fade_in)

    meta = dict(generator="from_csv", source=path, time_column=time_column,
                acceleration_column=acceleration_column, n_input=int(t_in.shape[0]),
                input_dt=float(np.median(dt_in)), input_uniform=uniform,
                resample="linear interpolation (numpy.interp)", dt=float(dt),
                time_offset=float(t_in[0]), mean_removed=mean, f_hp=float(f_hp),
                bins_removed=int(np.count_nonzero(low)), fade_in=float(fade_in),
                rms_resampled=float(np.sqrt(np.mean((acc - mean) ** 2))),
                rms=float(np.sqrt(np.mean(acc_f ** 2))), periodic=bool(periodic),
                x0=float(disp[0]), v0=float(vel[0]))
    return PlatformSignal(time=time, acceleration=acc_f, velocity=vel, displacement=disp,
                          dt=dt, axis=axis, meta=meta)


# ---- helpers --------------------------------------------------------------------------------

def _n_samples(duration: float, dt: float) -> int:
    """Number of steps in `duration`, which must be a whole number of steps."""
    if not (dt > 0 and duration > 0):
        raise ValueError(f"need duration > 0 and dt > 0, got duration={duration}, dt={dt}")
    n = int(round(duration / dt))
    if n < 2 or abs(n * dt - duration) > _GRID_TOL * dt:
        raise ValueError(f"duration={duration} s must be a whole number (>= 2) of steps dt={dt}")
    return n


def integrate_spectrum(spec: np.ndarray, n: int, dt: float):
    """(a, v, x) on an n-point grid from the rfft `spec` of a, integrated term by term.

    The DC and (for even n) Nyquist bins are dropped: the DC term has no bounded integral and
    the Nyquist bin of a/(i w) would be imaginary, which irfft cannot represent.
    """
    spec = spec.copy()
    spec[0] = 0.0
    if n % 2 == 0:
        spec[-1] = 0.0
    omega = 2.0 * np.pi * np.fft.rfftfreq(n, dt)
    omega[0] = 1.0  # bin 0 is zero; avoids 0/0
    acc = np.fft.irfft(spec, n)
    vel = np.fft.irfft(spec / (1j * omega), n)
    disp = np.fft.irfft(-spec / omega ** 2, n)
    return acc, vel, disp


def ramp_in(time, disp, vel, acc, fade_in: float):
    """Applies the ramp w to x and carries it exactly to v and a (see `random_vibration`)."""
    if fade_in == 0:
        return disp, vel, acc
    s = np.minimum(time / fade_in, 1.0)
    two_pi_s = 2.0 * np.pi * s
    w = s - np.sin(two_pi_s) / (2.0 * np.pi)
    dw = (1.0 - np.cos(two_pi_s)) / fade_in
    ddw = 2.0 * np.pi * np.sin(two_pi_s) / fade_in ** 2
    return w * disp, dw * disp + w * vel, ddw * disp + 2.0 * dw * vel + w * acc


def _read_record(path: str, time_column: str, acceleration_column: str):
    """Reads and checks the time and acceleration columns of a CSV file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    try:
        table = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable CSV file ({err})") from err
    table.columns = [str(c).strip() for c in table.columns]
    missing = [c for c in (time_column, acceleration_column) if c not in table.columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; found {list(table.columns)}")
    columns = []
    for name in (time_column, acceleration_column):
        text = table[name].str.strip()
        values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            i = bad[0]  # data row i is line i + 2 of the file (line 1 is the header)
            raise ValueError(f"{path}: column {name!r} has {bad.size} missing or non-numeric "
                             f"value(s), first {text.iloc[i]!r} on line {i + 2}")
        columns.append(values)
    t, a = columns
    if t.shape[0] < 2:
        raise ValueError(f"{path}: need at least 2 samples, found {t.shape[0]}")
    step = np.diff(t)
    if np.any(step <= 0):
        i = int(np.flatnonzero(step <= 0)[0])
        raise ValueError(f"{path}: {time_column!r} must increase strictly; line {i + 3} "
                         f"({t[i + 1]}) does not follow line {i + 2} ({t[i]})")
    return t, a

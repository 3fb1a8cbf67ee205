"""When is a simulated run a divergence? A pure rule on recorded responses, for every backend.

The backends flag a run themselves only when its state turns non-finite or its pelvis leaves
its settled position by more than `SimConfig.max_excursion` (0.5 m). That misses two ways a
run goes wrong while every number stays finite (issue 25):

- MuJoCo C detects a huge or NaN acceleration, prints "Nan, Inf or huge value in QACC ...
  unstable", **resets the state to the model's default pose** and carries on: the responses
  then jump (a teleport between two samples) and the body sits in a pose it never settled in
  (Swx = 1e9, Dwx = 0 in lateral motion: pelvis roll 1.1-1.8 rad, head z 0.35 m). Its warning
  counters (`MjData.warning[...].number`) say so directly; `engine_warnings` reads them.
- A body that falls over (Swx = Dwx = 0: trunk rolled by pi) is a finite, deterministic
  simulation, but not a seated human: its gains mean nothing.

Bounds, with the margins measured on the 2-core machine (MuJoCo C, thesis_initial with each
of the 16 thesis pairs at its grid corners, 10 s of each motion at 100 Hz): segment rotations
relative to settled reached 0.064 rad (bound 1 rad, 15x); translations exceeded the platform's
own peak displacement by 0.022 m (bound 0.25 m, 11x); sample-to-sample speeds reached
0.23 m/s and 1.03 rad/s (bounds 5 m/s and 30 rad/s, 20-30x). A teleport by a reset moves a
segment by 0.1-0.3 m within one 10 ms sample: 10-30 m/s.

Layer: physics (`simulate.physics`): imports `mjx_shm.model` and other physics modules only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

_SEGMENTS = ("head", "trunk", "pelvis")          # names.RESPONSE_SEGMENTS (layout of segments)
_DOFS = ("x", "y", "z", "roll", "pitch", "yaw")  # names.DOFS

# MuJoCo's warnings that mean the engine found the state bad and reset it (mj_checkPos,
# mj_checkVel, mj_checkAcc): the run after that point is not this parameter set's response.
RESET_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")
_ROWS = 256                                       # rows per chunk in `check_responses`


@dataclasses.dataclass(frozen=True)
class DivergenceLimits:
    """Bounds on recorded responses (module docstring says why these values).

    Attributes:
      max_rotation: rad, |roll|, |pitch|, |yaw| of any segment relative to its settled pose.
      max_translation: m, |x|, |y|, |z| of any segment beyond the platform's peak |displacement|.
      max_speed: m/s, translation change between consecutive samples over the sample time.
      max_angular_speed: rad/s, the same for the rotations.
    """

    max_rotation: float = 1.0
    max_translation: float = 0.25
    max_speed: float = 5.0
    max_angular_speed: float = 30.0


LIMITS = DivergenceLimits()


def _channel(k: int) -> str:
    seg, dof = divmod(k, len(_DOFS))
    return f"{_SEGMENTS[seg]} {_DOFS[dof]}"


def check_responses(segments, platform, sample_dt: float,
                    limits: DivergenceLimits = LIMITS) -> list[str | None]:
    """Why each run of a batch is implausible, or None where it is not.

    Args:
      segments: (B, T, 3, 6) responses (m, rad) relative to the settled state, layout of
        `rollout.Responses.segments`.
      platform: (T,) platform displacement (m).
      sample_dt: s between samples.
      limits: the bounds.

    Returns:
      B entries: None, or one line naming the first violated bound (channel, value, bound).
    """
    segs = np.asarray(segments)
    b = segs.shape[0]
    flat = segs.reshape(b, segs.shape[1], len(_SEGMENTS) * len(_DOFS))   # (B, T, 18)
    is_rot = np.tile(np.arange(len(_DOFS)) >= 3, len(_SEGMENTS))
    peak_platform = float(np.max(np.abs(platform))) if np.size(platform) else 0.0
    out: list[str | None] = [None] * b
    # Row chunks in the responses' own dtype: a GPU batch of 65,536 40-s runs is ~19 GB in
    # float32 already; whole-batch temporaries in float64 would not fit beside it.
    finite, amp, speed = [], [], []
    for lo in range(0, b, _ROWS):
        part = flat[lo:lo + _ROWS]
        ok = np.isfinite(part)
        finite.append(ok.all(axis=(1, 2)))
        part = np.where(ok, part, 0)
        amp.append(np.abs(part).max(axis=1) if part.shape[1] else np.zeros(part.shape[::2]))
        speed.append(np.abs(np.diff(part, axis=1)).max(axis=1) / sample_dt
                     if part.shape[1] > 1 else np.zeros(part.shape[::2]))
    if b:
        finite, amp, speed = (np.concatenate(x) for x in (finite, amp, speed))
    bound_amp = np.where(is_rot, limits.max_rotation, peak_platform + limits.max_translation)
    bound_speed = np.where(is_rot, limits.max_angular_speed, limits.max_speed)
    for i in range(b):
        if not finite[i]:
            out[i] = "non-finite response"
            continue
        over = np.flatnonzero(amp[i] > bound_amp)
        if over.size:
            k = over[np.argmax(amp[i, over] / bound_amp[over])]
            unit = "rad" if is_rot[k] else "m"
            what = ("from its settled orientation" if is_rot[k] else
                    f"(platform peak {peak_platform:.3g} m + {limits.max_translation:g} m)")
            out[i] = (f"{_channel(k)} {amp[i, k]:.3g} {unit} > {bound_amp[k]:.3g} {unit} "
                      f"{what}")
            continue
        over = np.flatnonzero(speed[i] > bound_speed)
        if over.size:
            k = over[np.argmax(speed[i, over] / bound_speed[over])]
            unit = "rad/s" if is_rot[k] else "m/s"
            out[i] = (f"{_channel(k)} jumps at {speed[i, k]:.3g} {unit} > {bound_speed[k]:g} "
                      f"{unit} between samples (a reset of the state?)")
    return out


def engine_warnings(data) -> dict[str, int]:
    """MuJoCo's counts of the warnings in `RESET_WARNINGS` from an `mujoco.MjData` (zero
    counts left out). They survive the engine's own reset (mj_checkAcc counts again after
    mj_resetData), so reading them once at the end of a run is enough."""
    import mujoco

    counts = {}
    for name in RESET_WARNINGS:
        n = int(data.warning[int(getattr(mujoco.mjtWarning, name))].number)
        if n:
            counts[name] = n
    return counts


def warnings_reason(counts: dict[str, int]) -> str | None:
    """One line for nonzero `engine_warnings` counts, None for none."""
    if not counts:
        return None
    listed = ", ".join(f"{k.removeprefix('mjWARN_')} x{v}" for k, v in sorted(counts.items()))
    return f"MuJoCo found the state unstable and reset it ({listed})"


def blank(segments, diverged):
    """`segments` with every row of a diverged run NaN: a diverged run's responses are no
    numbers (the backends hand back zeros or a reset body's motion, which would read as a
    valid answer downstream; issue 32). The array is changed in place where it is a
    writeable NumPy array, else copied, and only when some row diverged.

    Args:
      segments: (B, ...) responses, `rollout.Responses.segments` (a long record's or an
        ensemble's).
      diverged: (B,) bool.
    """
    flags = np.asarray(diverged, dtype=bool).reshape(-1)
    if not flags.any():
        return segments
    out = segments if (isinstance(segments, np.ndarray) and segments.flags.writeable
                       and np.issubdtype(segments.dtype, np.floating)) else np.array(
                           segments, dtype=np.result_type(np.asarray(segments).dtype, np.float32))
    out[flags] = np.nan
    return out


def judge(diverged, segments, platform, sample_dt: float, warnings=None,
          limits: DivergenceLimits = LIMITS) -> tuple[np.ndarray, list[str | None]]:
    """The backend's flags combined with `check_responses` and engine warnings.

    Args:
      diverged: (B,) flags raised by the backend (non-finite state, pelvis excursion).
      segments, platform, sample_dt, limits: as `check_responses`.
      warnings: None, or B `engine_warnings` dicts (MuJoCo C only).

    Returns:
      ((B,) bool: diverged, B reasons: None where the run is valid).
    """
    flags = np.asarray(diverged, dtype=bool).copy()
    reasons: list[str | None] = ["the simulator flagged it (non-finite state or pelvis "
                                 "excursion)" if f else None for f in flags]
    checked = check_responses(segments, platform, sample_dt, limits)
    for i in range(len(flags)):
        why = warnings_reason(warnings[i]) if warnings is not None else None
        # the engine's warnings name the cause (the backend flags such a run too)
        why = why or reasons[i] or checked[i]
        if why is not None:
            flags[i], reasons[i] = True, why
    return flags, reasons


def diverged_refusal(what: str, reasons: dict) -> str:
    """One line for a refused diverged run: `what` (e.g. "the lateral simulation of
    'swx.yaml'"), the runs (name -> reason, e.g. {"sim 0": "non-finite response"}) and
    the way to keep them."""
    listed = "; ".join(f"{k}: {why}" if k else str(why) for k, why in list(reasons.items())[:3])
    more = f" and {len(reasons) - 3} more" if len(reasons) > 3 else ""
    return (f"{what} diverged ({listed}{more}): a diverged run is no response, so nothing "
            f"was written; --keep-diverged writes its rows as NaN with diverged = true")

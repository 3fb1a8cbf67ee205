"""The 32 tuned parameters (Table 2-4), the fixed ones (Table 2-5), bundled sets and grids.

`Params` holds one value per Table 2-4 name; `to_array()` gives the (32,) vector in
`names.PARAM_NAMES` order that the simulator vmaps over. `apply_params_mjx` writes such a
vector into an `mjx.Model` (pure, traceable); `apply_params_mj` does the same in place on
a MuJoCo C model. `contact_coefficients` gives the penalty-contact stiffness and damping
of the 7 contact pairs (`names.CONTACT_PAIRS`).

Bundled sets (`get_set`, `SETS`):
- thesis_initial:  Table 4-1 "Initial values" (= Table 3-4 "Initial values").
- thesis_manual:   Table 3-2 (manual tuning of the 6 waist values) over thesis_initial.
                   The Table 3-2 values equal the Table 4-1 initial ones, so this set is
                   identical to thesis_initial.
- thesis_gradient: Table 3-4 "Final values of gradient search" over thesis_initial. Only
                   the first 18 rows (Swx..Dhz) survive in the text; the "continued" part
                   is missing, so the other 14 keep their initial values.
- thesis_grid:     Table 4-1 "Outcome values" (grid search result).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from mjx_shm import files
from mjx_shm.console import short
from mjx_shm.model import names

# --- Units and meanings (Table 2-4) ----------------------------------------
_ROT_S, _ROT_D, _LIN_S, _LIN_D = "N m/rad", "N m s/rad", "N/m", "N s/m"
PARAM_UNITS: dict[str, str] = {
    n: (_ROT_S if n[0] == "S" else _ROT_D) for n in names.PARAM_NAMES[:24]
} | {n: (_LIN_S if n[0] == "S" else _LIN_D) for n in names.PARAM_NAMES[24:]}

PARAM_DESCRIPTIONS: dict[str, str] = {
    "Swx": "waist rotational stiffness about x (J12)", "Dwx": "waist rotational damping about x (J12)",
    "Swy": "waist rotational stiffness about y (J12)", "Dwy": "waist rotational damping about y (J12)",
    "Swz": "waist rotational stiffness about z (J12)", "Dwz": "waist rotational damping about z (J12)",
    "Strx": "back spine stiffness about x (J3)", "Dtrx": "back spine damping about x (J3)",
    "Stry": "back spine stiffness about y (J3)", "Dtry": "back spine damping about y (J3)",
    "Strz": "back spine stiffness about z (J3)", "Dtrz": "back spine damping about z (J3)",
    "Shx": "hips stiffness about x (J4, J5)", "Dhx": "hips damping about x (J4, J5)",
    "Shy": "hips stiffness about y (J4, J5)", "Dhy": "hips damping about y (J4, J5)",
    "Shz": "hips stiffness about z (J4, J5)", "Dhz": "hips damping about z (J4, J5)",
    "Snx": "neck stiffness about x (J8)", "Dnx": "neck damping about x (J8)",
    "Sny": "neck stiffness about y (J8)", "Dny": "neck damping about y (J8)",
    "Snz": "neck stiffness about z (J8)", "Dnz": "neck damping about z (J8)",
    "Swt": "waist translational stiffness along z (J11)", "Dwt": "waist translational damping along z (J11)",
    "Sp": "pelvis-seat pan surface stiffness (C1)", "Ds": "pelvis-seat pan surface damping (C1)",
    "Sto": "torso-backrest surface stiffness (C2)", "Dsb": "torso-backrest surface damping (C2)",
    "Sth": "thighs-seat pan surface stiffness (C3, C4)", "Dss": "thighs-seat pan surface damping (C3, C4)",
}


@dataclasses.dataclass(frozen=True)
class Params:
    """The 32 Table 2-4 parameters, SI units (see `PARAM_UNITS`). All must be finite and >= 0."""

    Swx: float; Dwx: float; Swy: float; Dwy: float; Swz: float; Dwz: float  # noqa: E702
    Strx: float; Dtrx: float; Stry: float; Dtry: float; Strz: float; Dtrz: float  # noqa: E702
    Shx: float; Dhx: float; Shy: float; Dhy: float; Shz: float; Dhz: float  # noqa: E702
    Snx: float; Dnx: float; Sny: float; Dny: float; Snz: float; Dnz: float  # noqa: E702
    Swt: float; Dwt: float; Sp: float; Ds: float; Sto: float; Dsb: float; Sth: float; Dss: float  # noqa: E702

    def __post_init__(self):
        for n in names.PARAM_NAMES:
            object.__setattr__(self, n, _check_value(n, getattr(self, n)))

    def to_array(self) -> np.ndarray:
        """Values as a float64 array, shape (32,), in `names.PARAM_NAMES` order."""
        return np.array([getattr(self, n) for n in names.PARAM_NAMES], dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in names.PARAM_NAMES}

    @classmethod
    def from_array(cls, theta) -> "Params":
        """From a (32,) vector in `names.PARAM_NAMES` order."""
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (len(names.PARAM_NAMES),):
            raise ValueError(f"parameter vector must have shape (32,), got {theta.shape}")
        return cls(**dict(zip(names.PARAM_NAMES, theta.tolist())))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], base: "Params | None" = None) -> "Params":
        """From a name -> value mapping; names missing from `values` come from `base`.

        Raises:
          ValueError: an unknown name (the message names it), a missing name with no
            `base`, or a negative / non-numeric value (the message names the parameter).
        """
        unknown = [k for k in values if k not in names.PARAM_INDEX]
        if unknown:
            raise ValueError(f"unknown parameter name {short(unknown[0])} "
                             f"(Table 2-4 names: {', '.join(names.PARAM_NAMES)})")
        if base is None:
            missing = [n for n in names.PARAM_NAMES if n not in values]
            if missing:
                raise ValueError(f"missing parameter(s): {', '.join(missing)}")
            return cls(**dict(values))
        return dataclasses.replace(base, **dict(values))

    @classmethod
    def from_yaml(cls, path: str | Path, base: "Params | None" = None) -> "Params":
        """From a YAML file of `name: value` lines (the output of `mjx-shm params NAME`)."""
        return cls._from_yaml_data(files.read_yaml(path, "parameter file"), base)

    @classmethod
    def from_yaml_text(cls, text: str, base: "Params | None" = None) -> "Params":
        return cls._from_yaml_data(files.load_yaml(text, "parameter YAML"), base)

    @classmethod
    def _from_yaml_data(cls, data: Any, base: "Params | None") -> "Params":
        if not isinstance(data, Mapping):
            raise ValueError("parameter YAML must be a mapping of Table 2-4 names to values")
        return cls.from_dict(data, base=base)

    def replace(self, **values: float) -> "Params":
        """A copy with some values changed (same checks as `from_dict`)."""
        return Params.from_dict(values, base=self)

    def to_yaml(self, header: str = "") -> str:
        """`name: value  # unit` lines, loadable back by `from_yaml`."""
        lines = [f"# {line}" for line in header.splitlines()]
        lines += [f"{n}: {_yaml_float(getattr(self, n))}  # {PARAM_UNITS[n]}"
                  for n in names.PARAM_NAMES]
        return "\n".join(lines) + "\n"


def _check_value(name: str, value: Any) -> float:
    # PyYAML (YAML 1.1) reads "1e5" as a string: accept numeric strings for that reason.
    if isinstance(value, bool) or not isinstance(value, (int, float, str, np.number)):
        raise ValueError(f"parameter {name} must be a number, got {short(value)}")
    try:
        v = float(value)
    except ValueError:
        raise ValueError(f"parameter {name} must be a number, got {short(value)}") from None
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"parameter {name} must be finite and >= 0, got {short(value)}")
    return v


def _yaml_float(v: float) -> str:
    s = repr(float(v))
    # YAML 1.1 needs a dot in exponent floats ("1e+16" would load as a string).
    if "e" in s and "." not in s:
        s = s.replace("e", ".0e")
    return s


@dataclasses.dataclass(frozen=True)
class FixedParams:
    """Predefined values (Table 2-5) plus our documented extras.

    Table 2-5 gives J9 "ankle" 497 and J10 "knee" 1500 N m/rad, while Table 2-1 names J9
    and J10 the right and left ankles. Read as: both ankles 497, both knees 1500.
    """

    ankle_stiffness: float = 497.0    # N m/rad, Table 2-5 (J9), both ankles
    knee_stiffness: float = 1500.0    # N m/rad, Table 2-5 (J10), both knees
    ankle_damping: float = 5.0        # N m s/rad, our choice (not given in the thesis)
    knee_damping: float = 5.0         # N m s/rad, our choice (not given in the thesis)
    feet_stiffness: float = 19843.0   # N/m, Table 2-5 (C5 feet-floor)
    feet_damping: float = 3.0         # N s/m, Table 2-5 (C5 feet-floor)
    backrest_friction: float = 0.8    # Sec 4.2.1
    seat_friction: float = 0.8        # our choice (Sec 4.4: seat-pan friction is "high")
    floor_friction: float = 0.8       # our choice

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _check_value(f.name, getattr(self, f.name)))


# --- Bundled sets ----------------------------------------------------------
# Table 4-1 "Initial values" (Table 3-4 "Initial values" agree for its 18 rows).
_THESIS_INITIAL = dict(
    Swx=10000, Dwx=10, Swy=50000, Dwy=10, Swz=50, Dwz=10,
    Strx=10000, Dtrx=10, Stry=10000, Dtry=10, Strz=20, Dtrz=10,
    Shx=100, Dhx=20, Shy=2000, Dhy=20, Shz=2000, Dhz=20,
    Snx=8000, Dnx=20, Sny=2000, Dny=2, Snz=50, Dnz=50,
    Swt=200000, Dwt=5,        # Swt 200000 is above its Table 4-1 upper bound 50000: as printed
    Sp=80000, Ds=950, Sto=100000, Dsb=800,
    Sth=1000, Dss=950,        # Sth 1000 is below its Table 4-1 lower bound 10000: as printed
)
# Table 4-1 "Outcome values" of the grid search.
_THESIS_GRID = dict(
    Swx=500, Dwx=0, Swy=80000, Dwy=0, Swz=50, Dwz=10,
    Strx=40000, Dtrx=0, Stry=3000, Dtry=0, Strz=60, Dtrz=300,
    Shx=60000, Dhx=50, Shy=2000, Dhy=0, Shz=2000, Dhz=20,
    Snx=8000, Dnx=20, Sny=9000, Dny=50, Snz=1000, Dnz=40,
    Swt=50000, Dwt=0, Sp=95000, Ds=750, Sto=40000, Dsb=1600, Sth=10000, Dss=1000,
)
# Table 3-2 manual tuning outcome (waist only).
_THESIS_MANUAL = dict(Swx=10000, Dwx=10, Swy=50000, Dwy=10, Swz=50, Dwz=10)
# Table 3-4 "Final values of gradient search" (rows Swx..Dhz; the continuation is missing).
_THESIS_GRADIENT = dict(
    Swx=9999.9984, Dwx=10.002203, Swy=49999.9554, Dwy=9.91234901, Swz=49.992981, Dwz=9.9992664,
    Strx=9999.9991, Dtrx=9.9965969, Stry=10000, Dtry=10, Strz=19.996525, Dtrz=9.9946786,
    Shx=99.508663, Dhx=19.915477, Shy=1997.5683, Dhy=19.749846, Shz=1999.9991, Dhz=19.999547,
)

SETS: tuple[str, ...] = ("thesis_initial", "thesis_manual", "thesis_gradient", "thesis_grid")
SET_SOURCES: dict[str, str] = {
    "thesis_initial": "Wu 2022, Table 4-1 initial values",
    "thesis_manual": "Wu 2022, Table 3-2 (manual tuning, waist) over Table 4-1 initial values",
    "thesis_gradient": "Wu 2022, Table 3-4 final gradient-search values (Swx..Dhz) over Table 4-1 initial values",
    "thesis_grid": "Wu 2022, Table 4-1 outcome values of grid search",
}


def get_set(name: str) -> Params:
    """A bundled parameter set by name (one of `SETS`)."""
    initial = Params.from_dict(_THESIS_INITIAL)
    sets = {
        "thesis_initial": initial,
        "thesis_manual": initial.replace(**_THESIS_MANUAL),
        "thesis_gradient": initial.replace(**_THESIS_GRADIENT),
        "thesis_grid": Params.from_dict(_THESIS_GRID),
    }
    if name not in sets:
        raise ValueError(f"unknown parameter set {short(name)} (bundled: {', '.join(SETS)})")
    return sets[name]


# --- Parameter sets named on a command line ---------------------------------
# One rule for every command that takes a parameter set (simulate, comfort, render, view,
# identify, sweep refine; a sweep's `start: {file: ...}` too): a parameter file gives all 32
# Table 2-4 names, or the names it lacks come from a bundled set the user names (`--base
# NAME` on the command line), and every output names that base. A file is never completed
# silently (issue 32: `simulate` once took the missing names from thesis_grid unasked while
# `sweep` refused the same file).

@dataclasses.dataclass(frozen=True)
class ParamSource:
    """A parameter set as a command line named it.

    Attributes:
      params: the 32 values.
      spec: what was given: a bundled set name or a YAML file path.
      base: the bundled set the missing names came from, or None (a bundled set, or a
        complete file).
      completed: the names taken from `base` (empty when it is None).
    """

    params: Params
    spec: str
    base: str | None = None
    completed: tuple[str, ...] = ()

    def label(self) -> str:
        """How outputs name the set, e.g. "swx.yaml" or "swx.yaml (30 of 32 values from
        thesis_grid)"."""
        if self.base is None:
            return self.spec
        return f"{self.spec} ({len(self.completed)} of {len(names.PARAM_NAMES)} values from " \
               f"{self.base})"

    def meta(self) -> dict[str, str]:
        """File metadata naming the set: `params` and, where a base completed it,
        `params_base` and `params_from_base` (the names it gave)."""
        out = {"params": self.spec}
        if self.base is not None:
            out |= {"params_base": self.base, "params_from_base": ",".join(self.completed)}
        return out


def complete(values: Mapping[str, Any], where: str, base: str | None = None,
             base_option: str | None = "--base") -> tuple[Params, tuple[str, ...]]:
    """The rule above on a mapping read from a file: (the set, the names taken from `base`).

    Args:
      values: name -> value, as read from `where`.
      where: the file, for messages.
      base: a bundled set name (`SETS`) to take missing names from, or None to refuse them.
      base_option: how the user names a base, for the refusal (None: where there is none,
        a sweep's files).

    Raises:
      ValueError: naming `where` and the problem (unknown or missing names, a bad value,
        an unknown base).
    """
    if not isinstance(values, Mapping):
        raise ValueError(f"{where}: expected a mapping of Table 2-4 names to values")
    unknown = [str(k) for k in values if k not in names.PARAM_INDEX]
    if unknown:
        raise ValueError(f"{where}: unknown parameter name {unknown[0]!r} "
                         f"(Table 2-4 names: {', '.join(names.PARAM_NAMES)})")
    missing = tuple(n for n in names.PARAM_NAMES if n not in values)
    try:
        if not missing:
            return Params.from_dict(values), ()
        if base is None:
            how = (f" or name a bundled set to complete them from ({base_option} "
                   f"{' | '.join(SETS)})" if base_option else "")
            raise ValueError(
                f"missing parameters {', '.join(missing)} ({len(missing)} of "
                f"{len(names.PARAM_NAMES)}); give all {len(names.PARAM_NAMES)} (`mjx-shm params "
                f"thesis_grid` prints a complete file){how}")
        return Params.from_dict(values, base=get_set(base)), missing
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


def load_params(spec: str, base: str | None = None) -> ParamSource:
    """A bundled set name or a YAML file of `name: value` lines, by the rule above.

    Args:
      spec: a name of `SETS`, or the path of a YAML file (`mjx-shm params NAME` writes one).
      base: a bundled set that completes a file lacking names (the command line's --base);
        None refuses such a file.

    Raises:
      FileNotFoundError: `spec` looks like a file (.yaml/.yml) that does not exist.
      ValueError: an unknown set name, an unknown base, or a file that breaks the rule
        (the message names the file and the names).
    """
    if base is not None and base not in SETS:
        raise ValueError(f"--base {base!r}: unknown parameter set (bundled: {', '.join(SETS)})")
    if spec in SETS:
        return ParamSource(get_set(spec), spec)
    path = Path(spec)
    if not path.is_file():
        if path.suffix in (".yaml", ".yml"):
            raise FileNotFoundError(f"parameter file {path} does not exist")
        raise ValueError(f"unknown parameter set {spec!r} (bundled: {', '.join(SETS)}; or a "
                         f"YAML file of Table 2-4 values)")
    data = files.read_yaml(path, "parameter file")    # its errors name the file, bounded
    params, completed = complete(data, str(path), base)
    return ParamSource(params, spec, base if completed else None, completed)


# --- Grid bounds and resolutions -------------------------------------------
# Table 3-5 exactly as printed: name -> (lower, upper, resolutions).
GRID_TABLE_PRINTED: dict[str, tuple[float, float, tuple[float, ...]]] = {
    "Swt": (10000, 50000, (10000,)), "Dwt": (0, 200, (25,)),
    "Sp": (60000, 100000, (5000,)), "Ds": (0, 2000, (250,)),
    "Sth": (10000, 100000, (10000,)), "Dss": (0, 1250, (250,)),
    "Shy": (1000, 10000, (1000,)), "Dhy": (0, 75, (25,)),
    "Swy": (1000, 100000, (1000, 10000)), "Dwy": (0, 100, (25,)),
    "Stry": (1000, 100000, (1000, 10000)), "Dtry": (0, 500, (100,)),
    "Sto": (10000, 100000, (10000,)), "Dsb": (0, 2000, (200,)),
    "Sny": (100, 10000, (100, 1000)), "Dny": (0, 100, (50,)),
    "Shx": (1000, 100000, (1000, 10000)), "Dhx": (0, 100, (25,)),
    "Shz": (1000, 100000, (1000, 10000)), "Dhz": (0, 100, (25,)),
    "Swx": (250, 100000, (250, 1000, 10000)), "Dwx": (0, 200, (50,)),
    "Swz": (100, 1000, (1000,)), "Dwz": (0, 100, (100,)),
    "Strx": (1000, 100000, (1000, 10000)), "Dtrx": (0, 300, (100,)),
}

# The grids we use, all 32 names: Table 3-5 as read, plus Table 4-1 bounds with our
# resolutions for the 6 parameters that Table 3-5 omits.
GRID_TABLE: dict[str, tuple[float, float, tuple[float, ...]]] = GRID_TABLE_PRINTED | {
    "Swz": (100, 1000, (100,)),            # printed 1000 does not divide 100..1000: read 100 (OCR)
    "Strz": (10, 1000, (10, 100)),         # Table 4-1 bounds; resolutions our choice
    "Dtrz": (0, 300, (100,)),              # Table 4-1 bounds; resolution our choice
    "Snx": (100, 10000, (100, 1000)),      # Table 4-1 bounds; resolutions our choice
    "Dnx": (0, 100, (25,)),                # Table 4-1 bounds; resolution our choice
    "Snz": (10, 10000, (10, 100, 1000)),   # Table 4-1 bounds; resolutions our choice
    "Dnz": (0, 80, (20,)),                 # Table 4-1 bounds; resolution our choice
}
GRID_SOURCE: dict[str, str] = {n: "Table 3-5" for n in GRID_TABLE_PRINTED} | {
    "Swz": "Table 3-5, resolution printed 1000 read as 100",
} | {n: "Table 4-1 bounds, resolution our choice"
     for n in ("Strz", "Dtrz", "Snx", "Dnx", "Snz", "Dnz")}


def grid_values(name: str, finer: int = 1) -> np.ndarray:
    """Grid nodes of one parameter (float64, ascending), from `GRID_TABLE`.

    Resolutions r0 < r1 < ... apply on the sub-ranges [lower, r1], [r1, r2], ...,
    [r_last, upper], each stepped by its own resolution; e.g. Swy 1000..100000 by
    (1000, 10000) gives 1000, 2000, ..., 10000, 20000, ..., 100000. `finer` divides every
    step (not the breakpoints): 10 gives 1000, 1100, ..., 10000, 11000, ..., 100000.
    """
    if name not in GRID_TABLE:
        raise ValueError(f"no grid for {name!r}")
    if int(finer) != finer or finer < 1:
        raise ValueError(f"finer must be an integer >= 1, got {finer!r}")
    lower, upper, res = GRID_TABLE[name]
    edges = (lower, *res[1:], upper)
    nodes = []
    for r, lo, hi in zip(res, edges[:-1], edges[1:]):
        r = r / finer
        n = round((hi - lo) / r)
        if n < 0 or abs(lo + n * r - hi) > 1e-9 * max(abs(hi), 1.0):
            raise ValueError(f"grid of {name}: resolution {r} does not divide [{lo}, {hi}]")
        nodes.append(lo + r * np.arange(n + 1, dtype=np.float64))
    return np.unique(np.concatenate(nodes))


# --- Mapping into a model ----------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ParamMap:
    """Where each parameter goes in a compiled model (static ints, hashable tuples).

    Attributes:
      stiff_param, stiff_jnt: theta[stiff_param[i]] -> jnt_stiffness[stiff_jnt[i]].
      damp_param, damp_dof:   theta[damp_param[i]]  -> dof_damping[damp_dof[i]].
    Parameters whose joint is absent (waist_tz in the no-waist variant) are left out.
    """

    stiff_param: tuple[int, ...]
    stiff_jnt: tuple[int, ...]
    damp_param: tuple[int, ...]
    damp_dof: tuple[int, ...]

    @classmethod
    def from_model(cls, m) -> "ParamMap":
        """From a `mujoco.MjModel` or an `mjx.Model` (uses only names and jnt_dofadr)."""
        buf = bytes(m.names)
        adr = np.asarray(m.name_jntadr)
        jnt_id = {buf[a:buf.index(b"\0", a)].decode(): j for j, a in enumerate(adr)}
        dofadr = np.asarray(m.jnt_dofadr)
        sp, sj, dp, dd = [], [], [], []
        for pname, joints in names.JOINT_PARAMS.items():
            for jname in joints:
                if jname not in jnt_id:
                    continue
                j = jnt_id[jname]
                if pname[0] == "S":
                    sp.append(names.PARAM_INDEX[pname]); sj.append(j)  # noqa: E702
                else:
                    dp.append(names.PARAM_INDEX[pname]); dd.append(int(dofadr[j]))  # noqa: E702
        return cls(tuple(sp), tuple(sj), tuple(dp), tuple(dd))


def apply_params_mjx(mx, theta, pmap: ParamMap | None = None):
    """`mx` with jnt_stiffness and dof_damping set from `theta` (shape (32,)). Pure; vmappable.

    Args:
      mx: an `mjx.Model` of the SHM scene.
      theta: parameter vector, shape (32,), `names.PARAM_NAMES` order.
      pmap: precomputed `ParamMap.from_model(m)`; computed from `mx` if None.
    Returns:
      The updated `mjx.Model`.
    """
    import jax.numpy as jnp

    pmap = pmap or ParamMap.from_model(mx)
    theta = jnp.asarray(theta)
    stiff = mx.jnt_stiffness.at[np.asarray(pmap.stiff_jnt, dtype=np.int64)].set(
        theta[np.asarray(pmap.stiff_param, dtype=np.int64)].astype(mx.jnt_stiffness.dtype))
    damp = mx.dof_damping.at[np.asarray(pmap.damp_dof, dtype=np.int64)].set(
        theta[np.asarray(pmap.damp_param, dtype=np.int64)].astype(mx.dof_damping.dtype))
    return mx.replace(jnt_stiffness=stiff, dof_damping=damp)


def apply_params_mj(m, theta, pmap: ParamMap | None = None) -> None:
    """Set jnt_stiffness and dof_damping of a `mujoco.MjModel` in place from `theta` (32,)."""
    pmap = pmap or ParamMap.from_model(m)
    theta = np.asarray(theta, dtype=np.float64)
    m.jnt_stiffness[list(pmap.stiff_jnt)] = theta[list(pmap.stiff_param)]
    m.dof_damping[list(pmap.damp_dof)] = theta[list(pmap.damp_param)]


def contact_coefficients(theta, fixed: FixedParams = FixedParams()):
    """Penalty-contact stiffness and damping per pair, in `names.CONTACT_PAIRS` order.

    Args:
      theta: parameter vectors, shape (..., 32).
      fixed: supplies the feet-floor values (pairs whose parameter is None).
    Returns:
      (k, c): arrays of shape (..., 7), N/m and N s/m.
    """
    import jax.numpy as jnp

    theta = jnp.asarray(theta)
    if not jnp.issubdtype(theta.dtype, jnp.floating):
        theta = theta.astype(float)
    batch = theta.shape[:-1]

    def column(pname, const):
        if pname is None:
            return jnp.full(batch, const, dtype=theta.dtype)
        return theta[..., names.PARAM_INDEX[pname]]

    k = jnp.stack([column(p[3], fixed.feet_stiffness) for p in names.CONTACT_PAIRS], axis=-1)
    c = jnp.stack([column(p[4], fixed.feet_damping) for p in names.CONTACT_PAIRS], axis=-1)
    return k, c

"""Sweep definitions: the YAML schema of a whole run, as frozen dataclasses.

Every key is documented in docs/sweeps.md. Errors name the file, the key path and
the problem, e.g. ``sweeps/demo.yaml: pairs[1].grid.Sp.resolution: ...``.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from mjx_shm.model import names, params as params_lib
from mjx_shm.search.grid import Axis, GridError, PairGrid
from mjx_shm.search.loop import SCHEDULES, SearchSettings, check_concurrent
from mjx_shm.search.settings import BAND, MODES as REFINE_MODES, RefineSettings
from mjx_shm.simulate.settings import FADE_IN_S, SimSettings

CRITERIA = ("new", "original")            # Eqs 6.1-6.4 / Eqs 3.2-3.7
CHUNK_SIZE = 128                          # `batch.chunk_size` unless given

# Stiffness -> its damping, for the same joint (Table 2-4) or contact (Table 2-5).
STIFFNESS_DAMPING: dict[str, str] = {
    s: "D" + s[1:] for s in names.JOINT_PARAMS
    if s.startswith("S") and names.JOINT_PARAMS.get("D" + s[1:]) == names.JOINT_PARAMS[s]
}
STIFFNESS_DAMPING.update({s: d for _, _, _, s, d in names.CONTACT_PAIRS if s is not None})


class ConfigError(ValueError):
    """A sweep definition is invalid (message: ``FILE: KEY.PATH: problem``)."""


# --- Bounded inputs (issue 25). ------------------------------------------------------

# A sweep or parameter file is a few kB; 1 MiB is generous and a 50 MB file (which hung the
# pure-Python loader for minutes) is refused at once, naming the file.
MAX_YAML_BYTES = 1 << 20
# Grid nodes per pass (all pairs, before refinement). sweeps/thesis_fine.yaml has 101,236;
# 1e6 is ~10 GPU-minutes per pass, and a 1e7 grid held ~4 GB of nodes without a word.
# `max_nodes:` in the YAML (or --force) raises it.
MAX_NODES = 1_000_000
MAX_TABLE_FACTOR = 1000         # `{table: N}`: Table 3-5 steps divided by at most this

_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # the C parser where built


class _UniqueKeyLoader(_BaseLoader):
    """Safe loader that refuses duplicate mapping keys (PyYAML keeps the last one silently,
    so `Sp: 1` ... `Sp: 2` in one mapping would run with 2 and never say so)."""


def _unique_mapping(loader, node, deep=False):
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            continue                  # construct_mapping reports unhashable keys itself
        if key in seen:
            mark = key_node.start_mark
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {seen[key] + 1}, again at "
                            f"line {mark.line + 1})", mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def read_yaml(path: str | Path, what: str = "file") -> Any:
    """Parse a YAML file: size-limited, UTF-8, duplicate keys refused; errors name the file.

    Raises:
      FileNotFoundError: no such file. ConfigError: too large, not UTF-8, not YAML.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {str(path)!r} not found")
    size = path.stat().st_size
    if size > MAX_YAML_BYTES:
        raise ConfigError(f"{path}: {size:,} bytes, larger than the {MAX_YAML_BYTES:,} bytes a "
                          f"{what} may have; is it the right file?")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}, line {line})") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)   # noqa: S506 - a safe loader
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {_one_line(err)}") from None


def _one_line(err: yaml.YAMLError) -> str:
    """PyYAML's multi-line message as one line: problem (and context) at line L, column C."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if mark is None or problem is None:
        return " ".join(str(err).split())
    context = getattr(err, "context", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}"
    return f"{problem}{f' ({context})' if context else ''} at {where}"


# --- The schema. -------------------------------------------------------------------

@dataclass(frozen=True)
class SyntheticSpec:
    """A reference synthesised from a bundled parameter set (not measured data)."""

    params: str = "thesis_grid"
    seed: int = 0
    noise: float = 0.05


@dataclass(frozen=True)
class ReferenceSpec:
    """Exactly one of `file` (resolved, absolute) or `synthetic`; `found_via` says how
    a relative `file` was resolved."""

    file: Path | None = None
    synthetic: SyntheticSpec | None = None
    found_via: str = ""


@dataclass(frozen=True)
class StartSpec:
    """Start parameters: a bundled set or a parameter file (e.g. a previous params.yaml),
    then `values` overrides. `file_values` holds the file's 32 values."""

    set: str | None = "thesis_initial"
    file: Path | None = None
    file_values: tuple[tuple[str, float], ...] = ()
    values: tuple[tuple[str, float], ...] = ()

    def theta(self) -> np.ndarray:
        """Start vector, shape (32,), in `names.PARAM_NAMES` order."""
        if self.set is not None:
            base = bundled_set(self.set)
        else:
            base = _vector(dict(self.file_values))
        for name, value in self.values:
            base[names.PARAM_INDEX[name]] = value
        return base


@dataclass(frozen=True)
class CriterionSpec:
    """`name` in `CRITERIA`; `g_ref` (Eq 3.2) for "original" only, None: the default."""

    name: str = "new"
    g_ref: float | None = None


def free_params(pairs) -> tuple[str, ...]:
    """The parameters of `pairs` in order (each once): what `refine:` and `identify:`
    free when they list none."""
    return tuple(dict.fromkeys(n for g in pairs for n in g.names))


def default_refine(pairs) -> RefineSettings:
    """`refine: true`: the defaults of `RefineSettings`, freeing every parameter of `pairs`."""
    return RefineSettings(params=free_params(pairs))


IDENTIFY_JACOBIANS = ("central", "autodiff", "both")   # mjx_shm.identify.study.JACOBIAN_MODES
IDENTIFY_SIGMAS = ("residuals", "coherence")           # mjx_shm.identify.study.SIGMA_SOURCES


@dataclass(frozen=True)
class IdentifySpec:
    """Optional identifiability analysis at the sweep's result (YAML `identify:`,
    docs/identify.md). Not part of the definition hash: it runs after the search.

    Attributes:
      params: free parameters; () means every parameter of `pairs`.
      motions: motions whose residuals enter.
      jacobian: "central", "autodiff" or "both"; step: central-difference step in log space.
      sigma: noise level from the "residuals" or the reference's "coherence".
      recovery: hidden sets of a recovery study (0: none); noise, seed, iterations: its
        synthetic references' noise, the draws' seed, Levenberg-Marquardt iterations;
        same_excitation: references with the fit's own excitation (noise the only difference).
    """

    params: tuple[str, ...] = ()
    motions: tuple[str, ...] = names.MOTIONS
    jacobian: str = "central"
    step: float = 1e-3
    sigma: str = "residuals"
    recovery: int = 0
    noise: float = 0.05
    seed: int = 0
    iterations: int = 6
    same_excitation: bool = False

    def free_params(self, pairs) -> tuple[str, ...]:
        """`params`, or the parameters of `pairs` in order (each once)."""
        if self.params:
            return self.params
        return tuple(dict.fromkeys(n for g in pairs for n in g.names))


@dataclass(frozen=True)
class SweepConfig:
    """A whole run. `pairs` are the grids in tuning order; `loop` the search settings."""

    name: str
    reference: ReferenceSpec
    pairs: tuple[PairGrid, ...]
    start: StartSpec = field(default_factory=StartSpec)
    simulation: SimSettings = field(default_factory=lambda: SimSettings(chunk_size=CHUNK_SIZE))
    criterion: CriterionSpec = field(default_factory=CriterionSpec)
    loop: SearchSettings = field(default_factory=SearchSettings)
    output: Path = Path("results")
    source: Path | None = None
    refine: RefineSettings | None = None      # gradient refinement after the search
    identify: IdentifySpec | None = None      # identifiability analysis after the search

    @property
    def n_nodes(self) -> int:
        """Grid nodes of one pass (without the incumbent rows)."""
        return sum(g.size for g in self.pairs)

    def start_theta(self) -> np.ndarray:
        return self.start.theta()

    def definition(self) -> dict[str, Any]:
        """Everything that decides the search path (not: name, output, the batch sizes
        chunk_size/devices, and the stopping settings max_passes/abs_tol/rel_tol, so a run
        can be extended)."""
        ref = ({"synthetic": asdict(self.reference.synthetic)} if self.reference.synthetic
               else {"file_sha256": _file_hash(self.reference.file)})
        return {
            "reference": ref,
            "start": [float(x) for x in self.start_theta()],
            "simulation": {k: v for k, v in asdict(self.simulation).items()
                           if k not in ("chunk_size", "devices")},
            "criterion": asdict(self.criterion),
            "pairs": [{"motion": g.motion, g.stiffness.name: list(g.stiffness.values),
                       g.damping.name: list(g.damping.values), "order": list(g.names)}
                      for g in self.pairs],
            "refine": [self.loop.refine, self.loop.refine_factor if self.loop.refine else None],
        } | ({"schedule": self.loop.schedule} if self.loop.schedule != "sequential" else {})

    def definition_hash(self) -> str:
        text = json.dumps(self.definition(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- Bundled sets and grids (mjx_shm.model.params). ---------------------------------

def _vector(values: Mapping[str, float]) -> np.ndarray:
    return np.array([float(values[n]) for n in names.PARAM_NAMES], dtype=float)


def params_to_vector(p: Any) -> np.ndarray:
    """A `Params`, a name -> value mapping, or a (32,) array as a (32,) float array."""
    if isinstance(p, Mapping):
        return _vector(p)
    for method in ("as_array", "to_array", "vector"):
        f = getattr(p, method, None)
        if callable(f):
            return np.asarray(f(), dtype=float).reshape(-1)
    if all(hasattr(p, n) for n in names.PARAM_NAMES):
        return np.array([float(getattr(p, n)) for n in names.PARAM_NAMES], dtype=float)
    v = np.asarray(p, dtype=float).reshape(-1)
    if v.shape != (len(names.PARAM_NAMES),):
        raise ValueError(f"cannot read 32 parameters from {type(p).__name__}")
    return v


def bundled_set(name: str) -> np.ndarray:
    """`mjx_shm.model.params.get_set(name)` as a (32,) vector."""
    return params_to_vector(params_lib.get_set(name))


def table_axis(name: str, finer: int = 1) -> Axis:
    """The bundled Table 3-5 grid of one parameter (`mjx_shm.model.params.GRID_TABLE`),
    every resolution divided by `finer` (10: the 10x finer search wished for in Sec 6.1;
    same bounds and breakpoints, so the table's nodes are all kept).

    Raises:
      KeyError: no bundled grid for `name`.
    """
    if name not in params_lib.GRID_TABLE:
        raise KeyError(name)
    return Axis.from_values(name, params_lib.grid_values(name, finer))


def load_param_file(path: Path) -> dict[str, float]:
    """A parameter file (`name: value` per line, e.g. a sweep's params.yaml), all 32 names."""
    data = read_yaml(path, "parameter file")
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of parameter name -> value")
    unknown = [k for k in data if k not in names.PARAM_INDEX]
    missing = [n for n in names.PARAM_NAMES if n not in data]
    if unknown:
        hint = _suggest(unknown[0], names.PARAM_NAMES)
        raise ConfigError(f"{path}: {unknown[0]}: unknown parameter{hint}")
    if missing:
        raise ConfigError(f"{path}: missing parameters {', '.join(missing)}")
    out = {}
    for n in names.PARAM_NAMES:
        v = data[n]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"{path}: {n}: expected a non-negative number, got {v!r}")
        out[n] = float(v)
    return out


def _file_hash(path: Path | None) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else ""


def _suggest(word: str, choices) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


# --- Parsing. ------------------------------------------------------------------------

class _Ctx:
    """File name and base folder for error messages and relative paths."""

    def __init__(self, file: str, base_dir: Path):
        self.file, self.base_dir = file, base_dir

    def error(self, path: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.file}: {path or '(top level)'}: {problem}")

    def mapping(self, value, path: str, allowed: tuple[str, ...],
                required: tuple[str, ...] = ()) -> dict:
        if not isinstance(value, Mapping):
            raise self.error(path, f"expected a mapping with keys {', '.join(allowed)}, "
                                   f"got {type(value).__name__}")
        for key in value:
            if key not in allowed:
                raise self.error(_join(path, key), f"unknown key{_suggest(key, allowed)} "
                                                   f"(valid: {', '.join(allowed)})")
        for key in required:
            if key not in value:
                raise self.error(path, f"missing key {key!r}")
        return dict(value)

    def number(self, value, path: str, *, low: float | None = 0.0, strict: bool = False,
               integer: bool = False) -> float:
        ok = not isinstance(value, bool) and isinstance(value, (int, float))
        if not ok or not math.isfinite(value) or (integer and value != int(value)):
            raise self.error(path, f"expected {'an integer' if integer else 'a number'}, "
                                   f"got {value!r}")
        if low is not None and (value <= low if strict else value < low):
            raise self.error(path, f"must be {'>' if strict else '>='} {low:g}, got {value!r}")
        return int(value) if integer else float(value)

    def optional_number(self, value, path: str, **kw) -> float | None:
        return None if value is None else self.number(value, path, **kw)

    def string(self, value, path: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str) or not value:
            raise self.error(path, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(path, f"unknown value {value!r}{_suggest(value, choices)} "
                                   f"(valid: {', '.join(choices)})")
        return value

    def boolean(self, value, path: str) -> bool:
        if not isinstance(value, bool):
            raise self.error(path, f"expected true or false, got {value!r}")
        return value

    def param(self, value, path: str) -> str:
        if not isinstance(value, str) or value not in names.PARAM_INDEX:
            raise self.error(path, f"unknown parameter {value!r}"
                                   f"{_suggest(value, names.PARAM_NAMES)}")
        return value

    def file_path(self, value, path: str) -> tuple[Path, str]:
        """Resolve a file against the YAML file's folder, then the current directory."""
        p = Path(self.string(value, path)).expanduser()
        if p.is_absolute():
            if not p.is_file():
                raise FileNotFoundError(f"{self.file}: {path}: file {str(p)!r} not found")
            return p, "absolute path"
        tries = [(self.base_dir / p, "relative to the YAML file's folder"),
                 (Path.cwd() / p, "relative to the current directory")]
        for candidate, how in tries:
            if candidate.is_file():
                return candidate.resolve(), f"{how} ({candidate.parent.resolve()})"
        looked = " and ".join(f"{c} ({how})" for c, how in tries)
        raise FileNotFoundError(f"{self.file}: {path}: file {str(p)!r} not found; "
                                f"looked in {looked}")

    def set_name(self, value, path: str) -> str:
        name = self.string(value, path)
        try:
            bundled_set(name)
        except ImportError:
            pass            # model package not installed yet: checked when the run starts
        except (KeyError, ValueError) as err:
            detail = err.args[0] if err.args else f"unknown parameter set {name!r}"
            raise self.error(path, str(detail)) from None
        return name


def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def _reference(ctx: _Ctx, value) -> ReferenceSpec:
    d = ctx.mapping(value, "reference", ("file", "synthetic"))
    if len(d) != 1:
        raise ctx.error("reference", "give exactly one of 'file' or 'synthetic'")
    if "file" in d:
        path, how = ctx.file_path(d["file"], "reference.file")
        return ReferenceSpec(file=path, found_via=how)
    s = ctx.mapping(d["synthetic"] or {}, "reference.synthetic", ("params", "seed", "noise"))
    return ReferenceSpec(synthetic=SyntheticSpec(
        params=ctx.set_name(s.get("params", "thesis_grid"), "reference.synthetic.params"),
        seed=ctx.number(s.get("seed", 0), "reference.synthetic.seed", integer=True),
        noise=ctx.number(s.get("noise", 0.05), "reference.synthetic.noise")))


def _values(ctx: _Ctx, value, path: str) -> tuple[tuple[str, float], ...]:
    if not isinstance(value, Mapping):
        raise ctx.error(path, "expected a mapping of parameter name -> value")
    return tuple((ctx.param(k, _join(path, k)), ctx.number(v, _join(path, k)))
                 for k, v in value.items())


def _start(ctx: _Ctx, value) -> StartSpec:
    if isinstance(value, str):
        return StartSpec(set=ctx.set_name(value, "start"))
    d = ctx.mapping(value, "start", ("set", "file", "values"))
    if ("set" in d) == ("file" in d):
        raise ctx.error("start", "give exactly one of 'set' or 'file' (plus optional 'values')")
    values = _values(ctx, d.get("values") or {}, "start.values")
    if "set" in d:
        return StartSpec(set=ctx.set_name(d["set"], "start.set"), values=values)
    path, _ = ctx.file_path(d["file"], "start.file")
    try:
        file_values = tuple(load_param_file(path).items())
    except ConfigError as err:                 # already names the parameter file
        raise ctx.error("start.file", str(err)) from None
    return StartSpec(set=None, file=path, file_values=file_values, values=values)


SIMULATION_KEYS = ("timestep", "duration", "sample_rate", "settle_time", "signal_seed",
                   "backend")                 # the YAML's `simulation:` block
BATCH_KEYS = ("chunk_size", "devices")        # the YAML's `batch:` block


def _simulation(ctx: _Ctx, value, batch) -> SimSettings:
    """`SimSettings` from the `simulation:` and `batch:` blocks."""
    d = ctx.mapping(value or {}, "simulation", SIMULATION_KEYS)
    b = ctx.mapping(batch or {}, "batch", BATCH_KEYS)
    base = SimSettings()
    p = lambda k: f"simulation.{k}"  # noqa: E731
    devices = b.get("devices")
    spec = SimSettings(
        timestep=ctx.number(d.get("timestep", base.timestep), p("timestep"), strict=True),
        duration=ctx.number(d.get("duration", base.duration), p("duration"), strict=True),
        sample_rate=ctx.number(d.get("sample_rate", base.sample_rate), p("sample_rate"),
                               strict=True),
        settle_time=ctx.number(d.get("settle_time", base.settle_time), p("settle_time")),
        signal_seed=ctx.number(d.get("signal_seed", base.signal_seed), p("signal_seed"),
                               integer=True),
        backend=ctx.string(d.get("backend", base.backend), p("backend"), names.BACKENDS),
        chunk_size=ctx.number(b.get("chunk_size", CHUNK_SIZE), "batch.chunk_size", low=1,
                              integer=True),
        devices=None if devices is None else ctx.number(devices, "batch.devices", low=1,
                                                        integer=True))
    if spec.timestep * spec.sample_rate > 1 + 1e-9:
        raise ctx.error(p("timestep"), f"{spec.timestep:g} s is longer than the sample "
                                       f"interval {1 / spec.sample_rate:g} s (sample_rate "
                                       f"{spec.sample_rate:g} Hz); the thesis's step is 0.001 s")
    if spec.duration < FADE_IN_S:
        raise ctx.error(p("duration"), f"{spec.duration:g} s is shorter than the excitation's "
                                       f"{FADE_IN_S:g} s fade-in; the thesis analyses 40 s")
    per_sample = 1.0 / (spec.timestep * spec.sample_rate)
    if per_sample < 1 - 1e-9 or abs(per_sample - round(per_sample)) > 1e-9 * per_sample:
        raise ctx.error(p("sample_rate"), f"{spec.sample_rate:g} Hz is not the simulation rate "
                                          f"{1 / spec.timestep:g} Hz divided by an integer")
    band_hz = BAND[1]                 # sampling must resolve the criterion band
    if spec.sample_rate <= 2 * band_hz:
        raise ctx.error(p("sample_rate"), f"{spec.sample_rate:g} Hz cannot resolve the "
                                          f"criterion band up to {band_hz:g} Hz (need > "
                                          f"{2 * band_hz:g} Hz)")
    return spec


def _criterion(ctx: _Ctx, value) -> CriterionSpec:
    if isinstance(value, str) or value is None:
        return CriterionSpec(ctx.string(value or "new", "criterion", CRITERIA))
    d = ctx.mapping(value, "criterion", ("name", "g_ref"), required=("name",))
    name = ctx.string(d["name"], "criterion.name", CRITERIA)
    if "g_ref" in d and name != "original":
        raise ctx.error("criterion.g_ref", "g_ref (Eq 3.2) applies to the original criterion only")
    return CriterionSpec(name, ctx.optional_number(d.get("g_ref"), "criterion.g_ref"))


def _table_factor(ctx: _Ctx, value, path: str) -> int | None:
    """1 for `table`, N for `{table: N}` (N times finer), None for anything else."""
    if value == "table":
        return 1
    if isinstance(value, Mapping) and "table" in value:
        d = ctx.mapping(value, path, ("table",))
        n = ctx.number(d["table"], _join(path, "table"), low=1, integer=True)
        if n > MAX_TABLE_FACTOR:
            raise ctx.error(_join(path, "table"), f"{n} times finer than Table 3-5 is more "
                                                  f"than {MAX_TABLE_FACTOR}")
        return n
    return None


def _axis(ctx: _Ctx, name: str, value, path: str) -> Axis:
    try:
        finer = _table_factor(ctx, value, path)
        if finer is not None:
            try:
                return table_axis(name, finer)
            except ImportError as err:
                raise ctx.error(path, f"'table' needs the bundled Table 3-5 grids "
                                      f"(mjx_shm.model.params): {err}") from None
            except KeyError:
                raise ctx.error(path, f"no bundled Table 3-5 grid for {name}; give lower, "
                                      f"upper and resolution") from None
        d = ctx.mapping(value, path, ("lower", "upper", "resolution", "values"))
        if "values" in d:
            if len(d) > 1:
                raise ctx.error(path, "give either 'values' or lower/upper/resolution")
            if not isinstance(d["values"], list) or not d["values"]:
                raise ctx.error(_join(path, "values"), "expected a non-empty list of numbers")
            vals = [ctx.number(v, f"{path}.values[{i}]", low=None)
                    for i, v in enumerate(d["values"])]
            return Axis.from_values(name, vals)
        d = ctx.mapping(value, path, ("lower", "upper", "resolution"),
                        required=("lower", "upper", "resolution"))
        res = d["resolution"] if isinstance(d["resolution"], list) else [d["resolution"]]
        res = [ctx.number(r, _join(path, "resolution"), low=None) for r in res]
        return Axis.from_range(name, ctx.number(d["lower"], _join(path, "lower"), low=None),
                               ctx.number(d["upper"], _join(path, "upper"), low=None), res)
    except GridError as err:
        raise ctx.error(_join(path, err.field) if err.field else path, str(err)) from None


def _pair(ctx: _Ctx, value, path: str) -> PairGrid:
    d = ctx.mapping(value, path, ("motion", "stiffness", "damping", "params", "grid",
                                  "allow_any_pair"), required=("motion",))
    motion = ctx.string(d["motion"], _join(path, "motion"), names.MOTIONS)
    if "params" in d:
        if "stiffness" in d or "damping" in d:
            raise ctx.error(path, "give either 'params' or 'stiffness' and 'damping'")
        if not isinstance(d["params"], list) or len(d["params"]) != 2:
            raise ctx.error(_join(path, "params"), "expected a list of two parameter names")
        a, b = (ctx.param(v, f"{path}.params[{i}]") for i, v in enumerate(d["params"]))
    else:
        for key in ("stiffness", "damping"):
            if key not in d:
                raise ctx.error(path, f"missing key {key!r} (or give 'params: [S, D]')")
        a = ctx.param(d["stiffness"], _join(path, "stiffness"))
        b = ctx.param(d["damping"], _join(path, "damping"))
    if a == b:
        raise ctx.error(path, f"pair uses {a} twice")
    any_pair = ctx.boolean(d.get("allow_any_pair", False), _join(path, "allow_any_pair"))
    if STIFFNESS_DAMPING.get(b) == a:
        a, b = b, a                                   # damping given first: reorder
    elif STIFFNESS_DAMPING.get(a) != b and not any_pair:
        hint = f" ({a} pairs with {STIFFNESS_DAMPING[a]})" if a in STIFFNESS_DAMPING else ""
        raise ctx.error(path, f"{a} and {b} are not the stiffness and damping of one joint or "
                              f"contact{hint}; set allow_any_pair: true to search them together")
    grid = d.get("grid", "table")
    gpath = _join(path, "grid")
    if _table_factor(ctx, grid, gpath) is not None:     # table, or {table: N} for both axes
        axes = {n: grid for n in (a, b)}
    else:
        axes = ctx.mapping(grid, gpath, (a, b))
        for n in (a, b):
            if n not in axes:
                raise ctx.error(gpath, f"no grid for {n}: give {{lower, upper, resolution}}, "
                                       f"{{values: [...]}} or 'table'")
    return PairGrid(motion, _axis(ctx, a, axes[a], _join(gpath, a)),
                    _axis(ctx, b, axes[b], _join(gpath, b)))


def _loop(ctx: _Ctx, value) -> SearchSettings:
    d = ctx.mapping(value or {}, "loop", ("max_passes", "abs_tol", "rel_tol", "refine",
                                          "refine_factor", "schedule"))
    base = SearchSettings()
    factor = ctx.number(d.get("refine_factor", base.refine_factor), "loop.refine_factor",
                        strict=True)
    if factor >= 1:
        raise ctx.error("loop.refine_factor", f"must be < 1, got {factor:g}")
    return SearchSettings(
        max_passes=ctx.number(d.get("max_passes", base.max_passes), "loop.max_passes",
                              low=1, integer=True),
        abs_tol=ctx.optional_number(d.get("abs_tol", base.abs_tol), "loop.abs_tol"),
        rel_tol=ctx.optional_number(d.get("rel_tol", base.rel_tol), "loop.rel_tol"),
        refine=ctx.boolean(d.get("refine", base.refine), "loop.refine"),
        refine_factor=factor,
        schedule=ctx.string(d.get("schedule", base.schedule), "loop.schedule", SCHEDULES))


def _refine(ctx: _Ctx, value, pairs) -> RefineSettings | None:
    if value is None or value is False:
        return None
    d = ctx.mapping({} if value is True else value, "refine",
                    ("params", "motions", "iterations", "learning_rate", "mode", "starts",
                     "spread", "seed"))
    base = default_refine(pairs)
    free = d.get("params", [])
    if not isinstance(free, list):
        raise ctx.error("refine.params", "expected a list of parameter names")
    free = tuple(ctx.param(v, f"refine.params[{i}]") for i, v in enumerate(free))
    if len(set(free)) != len(free):
        raise ctx.error("refine.params", "a parameter is listed twice")
    motions = d.get("motions", list(base.motions))
    if not isinstance(motions, list) or not motions:
        raise ctx.error("refine.motions", "expected a non-empty list of motions")
    motions = tuple(ctx.string(v, f"refine.motions[{i}]", names.MOTIONS)
                    for i, v in enumerate(motions))
    return RefineSettings(
        params=free or free_params(pairs), motions=motions,
        iterations=ctx.number(d.get("iterations", base.iterations), "refine.iterations",
                              integer=True),
        learning_rate=ctx.number(d.get("learning_rate", base.learning_rate),
                                 "refine.learning_rate", strict=True),
        mode=ctx.string(d.get("mode", base.mode), "refine.mode", REFINE_MODES),
        n_starts=ctx.number(d.get("starts", base.n_starts), "refine.starts", low=1,
                            integer=True),
        start_spread=ctx.number(d.get("spread", base.start_spread), "refine.spread"),
        seed=ctx.number(d.get("seed", base.seed), "refine.seed", integer=True))


def _identify(ctx: _Ctx, value) -> IdentifySpec | None:
    if value is None or value is False:
        return None
    d = ctx.mapping({} if value is True else value, "identify",
                    ("params", "motions", "jacobian", "step", "sigma", "recovery", "noise",
                     "seed", "iterations", "same_excitation"))
    base = IdentifySpec()
    free = d.get("params", [])
    if not isinstance(free, list):
        raise ctx.error("identify.params", "expected a list of parameter names")
    free = tuple(ctx.param(v, f"identify.params[{i}]") for i, v in enumerate(free))
    if len(set(free)) != len(free):
        raise ctx.error("identify.params", "a parameter is listed twice")
    unbounded = [n for n in free if n not in params_lib.GRID_TABLE]
    if unbounded:
        raise ctx.error("identify.params", f"no Table 3-5 bounds for {unbounded}")
    motions = d.get("motions", list(base.motions))
    if not isinstance(motions, list) or not motions:
        raise ctx.error("identify.motions", "expected a non-empty list of motions")
    motions = tuple(ctx.string(v, f"identify.motions[{i}]", names.MOTIONS)
                    for i, v in enumerate(motions))
    return IdentifySpec(
        params=free, motions=motions,
        jacobian=ctx.string(d.get("jacobian", base.jacobian), "identify.jacobian",
                            IDENTIFY_JACOBIANS),
        step=ctx.number(d.get("step", base.step), "identify.step", strict=True),
        sigma=ctx.string(d.get("sigma", base.sigma), "identify.sigma", IDENTIFY_SIGMAS),
        recovery=ctx.number(d.get("recovery", base.recovery), "identify.recovery", integer=True),
        noise=ctx.number(d.get("noise", base.noise), "identify.noise"),
        seed=ctx.number(d.get("seed", base.seed), "identify.seed", integer=True),
        iterations=ctx.number(d.get("iterations", base.iterations), "identify.iterations",
                              integer=True),
        same_excitation=ctx.boolean(d.get("same_excitation", base.same_excitation),
                                    "identify.same_excitation"))


TOP_KEYS = ("name", "reference", "start", "simulation", "criterion", "pairs", "loop", "batch",
            "output", "refine", "identify", "max_nodes")


def _check_size(ctx: _Ctx, pairs, limit: int) -> None:
    """Refuses more than `limit` grid nodes per pass, naming the largest grid."""
    total = sum(g.size for g in pairs)
    if total > limit:
        big = max(range(len(pairs)), key=lambda i: pairs[i].size)
        raise ctx.error("pairs", f"{total:,} grid nodes per pass, more than max_nodes "
                                 f"{limit:,} (largest: pairs[{big}], {pairs[big].size:,} nodes); "
                                 f"use coarser grids, or raise the limit with the top-level "
                                 f"key max_nodes: N (or --force)")


def parse_config(data: Any, source: str | Path = "<sweep>",
                 base_dir: str | Path | None = None, force: bool = False) -> SweepConfig:
    """A `SweepConfig` from parsed YAML.

    Args:
      data: the YAML document (a mapping).
      source: file name used in error messages.
      base_dir: folder that relative file paths are resolved against first
        (default: the current directory).
      force: lift the `max_nodes` limit (CLI --force).

    Raises:
      ConfigError (a ValueError) or FileNotFoundError, naming file and key path.
    """
    ctx = _Ctx(str(source), Path(base_dir) if base_dir is not None else Path.cwd())
    d = ctx.mapping(data, "", TOP_KEYS, required=("reference", "pairs"))
    name = ctx.string(d.get("name", Path(str(source)).stem), "name")
    if not isinstance(d["pairs"], list) or not d["pairs"]:
        raise ctx.error("pairs", "expected a non-empty list of pairs")
    pairs = tuple(_pair(ctx, p, f"pairs[{i}]") for i, p in enumerate(d["pairs"]))
    if not force:
        _check_size(ctx, pairs, ctx.number(d.get("max_nodes", MAX_NODES), "max_nodes", low=1,
                                           integer=True))
    config = SweepConfig(
        name=name,
        reference=_reference(ctx, d["reference"]),
        pairs=pairs,
        start=_start(ctx, d.get("start", "thesis_initial")),
        simulation=_simulation(ctx, d.get("simulation"), d.get("batch")),
        criterion=_criterion(ctx, d.get("criterion")),
        loop=_loop(ctx, d.get("loop")),
        output=Path(ctx.string(d.get("output", f"results/{name}"), "output")),
        source=Path(source) if base_dir is not None else None,
        refine=_refine(ctx, d.get("refine"), pairs),
        identify=_identify(ctx, d.get("identify")))
    if config.loop.schedule == "concurrent":
        try:
            check_concurrent(config.pairs)
        except ValueError as err:
            raise ctx.error("loop.schedule", str(err)) from None
    if config.refine is not None:     # refinement needs bounds (Table 3-5) for its transform
        unbounded = [n for n in config.refine.params if n not in params_lib.GRID_TABLE]
        if unbounded:
            raise ctx.error("refine.params", f"no Table 3-5 bounds for {unbounded}; list "
                            "bounded parameters explicitly")
    return config


def load_config(path: str | Path, force: bool = False) -> SweepConfig:
    """Read and validate a sweep YAML file (see docs/sweeps.md); `force` lifts `max_nodes`."""
    path = Path(path)
    data = read_yaml(path, "sweep file")
    return parse_config(data, source=path, base_dir=path.resolve().parent, force=force)


def with_overrides(config: SweepConfig, *, output: str | Path | None = None,
                   max_passes: int | None = None, schedule: str | None = None) -> SweepConfig:
    """`config` with CLI overrides (output and max_passes keep the definition hash; a
    schedule changes the search path, so it changes the hash: give it its own output)."""
    if output is not None:
        config = replace(config, output=Path(output))
    if max_passes is not None:
        config = replace(config, loop=replace(config.loop, max_passes=int(max_passes)))
    if schedule is not None:
        if schedule == "concurrent":
            check_concurrent(config.pairs)
        config = replace(config, loop=replace(config.loop, schedule=schedule))
    return config


def simulation_spec(values: Mapping[str, Any], source: str = "<settings>") -> SimSettings:
    """Validated `SimSettings` from one mapping of `simulation:` and `batch:` keys (e.g. CLI
    flags over a sweep's settings); errors name `source`."""
    values = dict(values)
    batch = {k: values.pop(k) for k in BATCH_KEYS if k in values}
    return _simulation(_Ctx(source, Path.cwd()), values, batch)

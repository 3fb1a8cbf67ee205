"""The blocks of a sweep YAML (`reference:`, `start:`, `simulation:`/`batch:`,
`criterion:`, `pairs:`, `loop:`, `refine:`, `identify:`): their frozen settings and one
parser each, `parse_<block>(ctx, value)`. `sweep.config` assembles them into a `SweepConfig`.

Every key is documented in docs/sweeps.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from mjx_shm.console import short
from mjx_shm.model import names, params as params_lib
from mjx_shm.search.grid import Axis, GridError, PairGrid
from mjx_shm.search.least_squares import PREFIT_REST_RANKS, LeastSquaresSettings
from mjx_shm.search.loop import SCHEDULES, SearchSettings
from mjx_shm.search.settings import BAND, MODES as REFINE_MODES, RefineSettings
from mjx_shm.simulate.settings import (FADE_IN_S, METHODS, SettingsError, SimSettings,
                                      check_memory)
from mjx_shm.sweep.inputs import (
    MAX_TABLE_FACTOR, ConfigError, Ctx, bundled_set, join_path, load_param_file,
    params_to_vector, table_axis,
)

CRITERIA = ("new", "original")            # Eqs 6.1-6.4 / Eqs 3.2-3.7


def _block(value):
    """An optional block: absent or `null` is empty; anything else (`[]` and `""` too) is
    checked as given."""
    return {} if value is None else value
CHUNK_SIZE = 128                          # `batch.chunk_size` unless given

# Stiffness -> its damping, for the same joint (Table 2-4) or contact (Table 2-5).
STIFFNESS_DAMPING: dict[str, str] = {
    s: "D" + s[1:] for s in names.JOINT_PARAMS
    if s.startswith("S") and names.JOINT_PARAMS.get("D" + s[1:]) == names.JOINT_PARAMS[s]
}
STIFFNESS_DAMPING.update({s: d for _, _, _, s, d in names.CONTACT_PAIRS if s is not None})


# --- The blocks' settings. ---------------------------------------------------------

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
            base = params_to_vector(dict(self.file_values))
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
      excitation_draws: M simulations with other excitation seeds for the intervals'
        excitation term (mjx_shm.identify.excitation); None ("auto" in YAML): 8 where the
        reference's excitation differs from the model's, 0 where it is the same.
      interval_scale: factor (>= 1) on the intervals' half widths (and so the labels), from a
        recovery study's calibration (YAML `calibration: FILE`, the calibration.json that
        `mjx-shm recover` writes, or `interval_scale: k`); 1: uncalibrated.
      calibration: the calibration.json it came from (None where given as a number or 1).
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
    excitation_draws: int | None = None
    interval_scale: float = 1.0
    calibration: Path | None = None

    def free_params(self, pairs) -> tuple[str, ...]:
        """`params`, or the parameters of `pairs` in order (each once)."""
        if self.params:
            return self.params
        return tuple(dict.fromkeys(n for g in pairs for n in g.names))


# --- Parsers. ------------------------------------------------------------------------

def parse_reference(ctx: Ctx, value) -> ReferenceSpec:
    d = ctx.mapping(value, "reference", ("file", "synthetic"))
    if len(d) != 1:
        raise ctx.error("reference", "give exactly one of 'file' or 'synthetic'")
    if "file" in d:
        path, how = ctx.file_path(d["file"], "reference.file")
        return ReferenceSpec(file=path, found_via=how)
    s = ctx.mapping(_block(d["synthetic"]), "reference.synthetic", ("params", "seed", "noise"))
    return ReferenceSpec(synthetic=SyntheticSpec(
        params=ctx.set_name(s.get("params", "thesis_grid"), "reference.synthetic.params"),
        seed=ctx.number(s.get("seed", 0), "reference.synthetic.seed", integer=True),
        noise=ctx.number(s.get("noise", 0.05), "reference.synthetic.noise")))


def _values(ctx: Ctx, value, path: str) -> tuple[tuple[str, float], ...]:
    if not isinstance(value, Mapping):
        raise ctx.error(path, "expected a mapping of parameter name -> value")
    return tuple((ctx.param(k, join_path(path, k)), ctx.number(v, join_path(path, k)))
                 for k, v in value.items())


def parse_start(ctx: Ctx, value) -> StartSpec:
    if isinstance(value, str):
        return StartSpec(set=ctx.set_name(value, "start"))
    d = ctx.mapping(value, "start", ("set", "file", "values"))
    if ("set" in d) == ("file" in d):
        raise ctx.error("start", "give exactly one of 'set' or 'file' (plus optional 'values')")
    values = _values(ctx, _block(d.get("values")), "start.values")
    if "set" in d:
        return StartSpec(set=ctx.set_name(d["set"], "start.set"), values=values)
    path, _ = ctx.file_path(d["file"], "start.file")
    try:
        file_values = tuple(load_param_file(path).items())
    except ConfigError as err:                 # already names the parameter file
        raise ctx.error("start.file", str(err)) from None
    return StartSpec(set=None, file=path, file_values=file_values, values=values)


SIMULATION_KEYS = ("timestep", "duration", "sample_rate", "settle_time", "signal_seed",
                   "backend", "ensemble", "ensemble_transient",
                   "method", "linear_motions", "screen_top_k")  # the `simulation:` block
BATCH_KEYS = ("chunk_size", "devices")        # the YAML's `batch:` block


def parse_simulation(ctx: Ctx, value, batch) -> SimSettings:
    """`SimSettings` from the `simulation:` and `batch:` blocks."""
    d = ctx.mapping(_block(value), "simulation", SIMULATION_KEYS)
    b = ctx.mapping(_block(batch), "batch", BATCH_KEYS)
    base = SimSettings()
    p = lambda k: f"simulation.{k}"  # noqa: E731
    devices = b.get("devices")
    values = dict(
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
                                                        integer=True),
        ensemble=ctx.number(d.get("ensemble", base.ensemble), p("ensemble"), low=1,
                            integer=True),
        ensemble_transient=ctx.number(d.get("ensemble_transient", base.ensemble_transient),
                                      p("ensemble_transient")),
        method=ctx.string(d.get("method", base.method), p("method"), METHODS),
        linear_motions=_linear_motions(ctx, d.get("linear_motions", base.linear_motions)),
        screen_top_k=ctx.number(d.get("screen_top_k", base.screen_top_k), p("screen_top_k"),
                                low=1, integer=True))
    try:                    # SimSettings checks that the ensemble's records can be analysed
        spec = SimSettings(**values)
    except SettingsError as err:
        raise ctx.error(p(err.key), err.problem) from None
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
    try:                    # before anything is allocated: a record the machine can hold
        check_memory(spec, spec.chunk_size * spec.ensemble)
    except SettingsError as err:
        raise ctx.error(p(err.key), err.problem) from None
    band_hz = BAND[1]                 # sampling must resolve the criterion band
    if spec.sample_rate <= 2 * band_hz:
        raise ctx.error(p("sample_rate"), f"{spec.sample_rate:g} Hz cannot resolve the "
                                          f"criterion band up to {band_hz:g} Hz (need > "
                                          f"{2 * band_hz:g} Hz)")
    return spec


def _linear_motions(ctx: Ctx, value) -> tuple[str, ...]:
    """`simulation.linear_motions`: a list of motions (may be empty)."""
    if not isinstance(value, (list, tuple)):
        raise ctx.error("simulation.linear_motions", "expected a list of motions")
    return tuple(ctx.string(v, f"simulation.linear_motions[{i}]", names.MOTIONS)
                 for i, v in enumerate(value))


def parse_criterion(ctx: Ctx, value) -> CriterionSpec:
    if isinstance(value, str) or value is None:
        return CriterionSpec(ctx.string(value or "new", "criterion", CRITERIA))
    d = ctx.mapping(value, "criterion", ("name", "g_ref"), required=("name",))
    name = ctx.string(d["name"], "criterion.name", CRITERIA)
    if "g_ref" in d and name != "original":
        raise ctx.error("criterion.g_ref", "g_ref (Eq 3.2) applies to the original criterion only")
    return CriterionSpec(name, ctx.optional_number(d.get("g_ref"), "criterion.g_ref"))


def _table_factor(ctx: Ctx, value, path: str) -> int | None:
    """1 for `table`, N for `{table: N}` (N times finer), None for anything else."""
    if value == "table":
        return 1
    if isinstance(value, Mapping) and "table" in value:
        d = ctx.mapping(value, path, ("table",))
        n = ctx.number(d["table"], join_path(path, "table"), low=1, integer=True)
        if n > MAX_TABLE_FACTOR:
            raise ctx.error(join_path(path, "table"), f"{n} times finer than Table 3-5 is more "
                                                  f"than {MAX_TABLE_FACTOR}")
        return n
    return None


def _axis(ctx: Ctx, name: str, value, path: str) -> Axis:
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
                raise ctx.error(join_path(path, "values"), "expected a non-empty list of numbers")
            vals = [ctx.number(v, f"{path}.values[{i}]", low=None)
                    for i, v in enumerate(d["values"])]
            return Axis.from_values(name, vals)
        d = ctx.mapping(value, path, ("lower", "upper", "resolution"),
                        required=("lower", "upper", "resolution"))
        res = d["resolution"] if isinstance(d["resolution"], list) else [d["resolution"]]
        res = [ctx.number(r, join_path(path, "resolution"), low=None) for r in res]
        return Axis.from_range(name, ctx.number(d["lower"], join_path(path, "lower"), low=None),
                               ctx.number(d["upper"], join_path(path, "upper"), low=None), res)
    except GridError as err:
        raise ctx.error(join_path(path, err.field) if err.field else path, str(err)) from None


def parse_pair(ctx: Ctx, value, path: str) -> PairGrid:
    d = ctx.mapping(value, path, ("motion", "stiffness", "damping", "params", "grid",
                                  "allow_any_pair"), required=("motion",))
    motion = ctx.string(d["motion"], join_path(path, "motion"), names.MOTIONS)
    if "params" in d:
        if "stiffness" in d or "damping" in d:
            raise ctx.error(path, "give either 'params' or 'stiffness' and 'damping'")
        if not isinstance(d["params"], list) or len(d["params"]) != 2:
            raise ctx.error(join_path(path, "params"), "expected a list of two parameter names")
        a, b = (ctx.param(v, f"{path}.params[{i}]") for i, v in enumerate(d["params"]))
    else:
        for key in ("stiffness", "damping"):
            if key not in d:
                raise ctx.error(path, f"missing key {key!r} (or give 'params: [S, D]')")
        a = ctx.param(d["stiffness"], join_path(path, "stiffness"))
        b = ctx.param(d["damping"], join_path(path, "damping"))
    if a == b:
        raise ctx.error(path, f"pair uses {a} twice")
    any_pair = ctx.boolean(d.get("allow_any_pair", False), join_path(path, "allow_any_pair"))
    if STIFFNESS_DAMPING.get(b) == a:
        a, b = b, a                                   # damping given first: reorder
    elif STIFFNESS_DAMPING.get(a) != b and not any_pair:
        hint = f" ({a} pairs with {STIFFNESS_DAMPING[a]})" if a in STIFFNESS_DAMPING else ""
        raise ctx.error(path, f"{a} and {b} are not the stiffness and damping of one joint or "
                              f"contact{hint}; set allow_any_pair: true to search them together")
    grid = d.get("grid", "table")
    gpath = join_path(path, "grid")
    if _table_factor(ctx, grid, gpath) is not None:     # table, or {table: N} for both axes
        axes = {n: grid for n in (a, b)}
    else:
        axes = ctx.mapping(grid, gpath, (a, b))
        for n in (a, b):
            if n not in axes:
                raise ctx.error(gpath, f"no grid for {n}: give {{lower, upper, resolution}}, "
                                       f"{{values: [...]}} or 'table'")
    return PairGrid(motion, _axis(ctx, a, axes[a], join_path(gpath, a)),
                    _axis(ctx, b, axes[b], join_path(gpath, b)))


LOOP_KEYS = ("max_passes", "abs_tol", "rel_tol", "refine", "refine_factor", "schedule",
             "strategy", "least_squares")
STRATEGIES = ("least_squares", "pairwise")   # the first is a new sweep's default (docs/sweeps.md)
LEAST_SQUARES_KEYS = tuple(f.name for f in dataclasses.fields(LeastSquaresSettings))
LEAST_SQUARES_CHOICES = {"prefit_rest_rank": PREFIT_REST_RANKS}   # the others: numbers


def parse_strategy(ctx: Ctx, value) -> tuple[str, LeastSquaresSettings | None]:
    """`loop.strategy` and, for least_squares, `loop.least_squares` (its settings)."""
    d = ctx.mapping(_block(value), "loop", LOOP_KEYS)
    strategy = ctx.string(d.get("strategy", STRATEGIES[0]), "loop.strategy", STRATEGIES)
    block = d.get("least_squares")
    if strategy != "least_squares":
        if block is not None:
            raise ctx.error("loop.least_squares", f"settings of the least_squares strategy, "
                                                  f"but loop.strategy is {strategy}")
        return strategy, None
    b = ctx.mapping(_block(block), "loop.least_squares", LEAST_SQUARES_KEYS)
    base = LeastSquaresSettings()
    kinds = {f.name: f.type for f in dataclasses.fields(LeastSquaresSettings)}
    values = {}
    for key in LEAST_SQUARES_KEYS:
        path, given = f"loop.least_squares.{key}", b.get(key, getattr(base, key))
        if key in LEAST_SQUARES_CHOICES:
            values[key] = ctx.string(given, path, LEAST_SQUARES_CHOICES[key])
            continue
        values[key] = ctx.number(given, path, integer=kinds[key] in ("int", int))
    try:
        return strategy, LeastSquaresSettings(**values)
    except ValueError as err:
        raise ctx.error("loop.least_squares", str(err)) from None


def parse_loop(ctx: Ctx, value) -> SearchSettings:
    d = ctx.mapping(_block(value), "loop", LOOP_KEYS)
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


def _param_list(ctx: Ctx, d: dict, block: str) -> tuple[str, ...]:
    """`block.params`: a list of distinct parameter names (empty if absent)."""
    free = d.get("params", [])
    if not isinstance(free, list):
        raise ctx.error(f"{block}.params", "expected a list of parameter names")
    free = tuple(ctx.param(v, f"{block}.params[{i}]") for i, v in enumerate(free))
    if len(set(free)) != len(free):
        raise ctx.error(f"{block}.params", "a parameter is listed twice")
    return free


def _motion_list(ctx: Ctx, d: dict, block: str, default) -> tuple[str, ...]:
    """`block.motions`: a non-empty list of motions (`default` if absent)."""
    motions = d.get("motions", list(default))
    if not isinstance(motions, list) or not motions:
        raise ctx.error(f"{block}.motions", "expected a non-empty list of motions")
    return tuple(ctx.string(v, f"{block}.motions[{i}]", names.MOTIONS)
                 for i, v in enumerate(motions))


def parse_refine(ctx: Ctx, value, pairs) -> RefineSettings | None:
    if value is None or value is False:
        return None
    d = ctx.mapping({} if value is True else value, "refine",
                    ("params", "motions", "iterations", "learning_rate", "mode", "starts",
                     "spread", "seed"))
    base = default_refine(pairs)
    free = _param_list(ctx, d, "refine")
    motions = _motion_list(ctx, d, "refine", base.motions)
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


def parse_identify(ctx: Ctx, value) -> IdentifySpec | None:
    if value is None or value is False:
        return None
    d = ctx.mapping({} if value is True else value, "identify",
                    ("params", "motions", "jacobian", "step", "sigma", "recovery", "noise",
                     "seed", "iterations", "same_excitation", "excitation_draws",
                     "interval_scale", "calibration"))
    base = IdentifySpec()
    scale, calibration = _interval_scale(ctx, d)
    free = _param_list(ctx, d, "identify")
    unbounded = [n for n in free if n not in params_lib.GRID_TABLE]
    if unbounded:
        raise ctx.error("identify.params", f"no Table 3-5 bounds for {unbounded}")
    motions = _motion_list(ctx, d, "identify", base.motions)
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
                                    "identify.same_excitation"),
        excitation_draws=_excitation_draws(ctx, d.get("excitation_draws", "auto")),
        interval_scale=scale, calibration=calibration)


def _interval_scale(ctx: Ctx, d: dict) -> tuple[float, Path | None]:
    """`identify.interval_scale` (a number >= 1) or `identify.calibration` (a recovery
    study's calibration.json, read here: the YAML's one translation), not both."""
    if "interval_scale" in d and "calibration" in d:
        raise ctx.error("identify", "give interval_scale or calibration, not both")
    if "calibration" not in d:
        scale = ctx.number(d.get("interval_scale", 1.0), "identify.interval_scale")
        if scale < 1.0:
            raise ctx.error("identify.interval_scale", f"must be >= 1 (a calibration only "
                                                       f"widens intervals), got {scale!r}")
        return float(scale), None
    path, _ = ctx.file_path(d["calibration"], "identify.calibration")
    try:
        got = json.loads(path.read_text())
        scale = got["interval_scale"]
    except (OSError, ValueError, TypeError, KeyError) as err:
        raise ctx.error("identify.calibration", f"{path} is not a recovery study's "
                                                f"calibration.json ({type(err).__name__}: "
                                                f"{str(err)[:200]})") from None
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) \
            or not math.isfinite(scale) or scale < 1.0:
        raise ctx.error("identify.calibration", f"{path}: interval_scale must be a number "
                                                f">= 1, got {scale!r}")
    return float(scale), path


def _excitation_draws(ctx: Ctx, value) -> int | None:
    """`identify.excitation_draws`: "auto" (None) or an integer >= 0."""
    if value == "auto" or value is None:
        return None
    if isinstance(value, str):
        raise ctx.error("identify.excitation_draws", f"expected auto or an integer >= 0, "
                                                     f"got {short(value)}")
    return ctx.number(value, "identify.excitation_draws", integer=True)

"""Sweep definitions: the YAML schema of a whole run, as frozen dataclasses.

This module holds the whole run (`SweepConfig`, its definition hash) and its entry points
(`load_config`, `parse_config`, `with_overrides`, `simulation_spec`); the blocks' settings
and parsers are in `sweep.blocks`, YAML reading and the error context in `sweep.inputs`.
Every key is documented in docs/sweeps.md. Errors name the file, the key path and
the problem, e.g. ``sweeps/demo.yaml: pairs[1].grid.Sp.resolution: ...``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from mjx_shm.model import params as params_lib
from mjx_shm.search.grid import PairGrid
from mjx_shm.search.least_squares import LeastSquaresSettings
from mjx_shm.search.loop import SearchSettings, check_concurrent
from mjx_shm.search.settings import RefineSettings
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.sweep.blocks import (
    BATCH_KEYS, CHUNK_SIZE, SIMULATION_KEYS, STRATEGIES, CriterionSpec, IdentifySpec,
    ReferenceSpec, StartSpec, default_refine, parse_criterion, parse_identify, parse_loop,
    parse_pair, parse_reference, parse_refine, parse_simulation, parse_start, parse_strategy,
)
from mjx_shm.sweep.inputs import (
    MAX_NODES, MAX_YAML_BYTES, ConfigError, Ctx, load_param_file, read_yaml,
)

# What callers import from here (the blocks' settings and the inputs live in sweep.blocks
# and sweep.inputs).
__all__ = ["ConfigError", "SweepConfig", "parse_config", "load_config", "with_overrides",
           "simulation_spec", "IdentifySpec", "default_refine", "load_param_file",
           "SIMULATION_KEYS", "MAX_YAML_BYTES"]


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
    # identifiability analysis after the search: on unless `identify: false`
    identify: IdentifySpec | None = field(default_factory=IdentifySpec)
    # the search strategy (`loop.strategy`): "least_squares" (with its settings) or the
    # thesis's "pairwise" search (`loop`'s passes)
    strategy: str = STRATEGIES[0]
    least_squares: LeastSquaresSettings | None = field(default_factory=LeastSquaresSettings)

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
            # as_dict: a long record's ensemble fields left out, so hashes of sweeps
            # written before ensembles existed are unchanged
            "simulation": {k: v for k, v in self.simulation.as_dict().items()
                           if k not in ("chunk_size", "devices")},
            "criterion": asdict(self.criterion),
            "pairs": [{"motion": g.motion, g.stiffness.name: list(g.stiffness.values),
                       g.damping.name: list(g.damping.values), "order": list(g.names)}
                      for g in self.pairs],
            "refine": [self.loop.refine, self.loop.refine_factor if self.loop.refine else None],
        } | ({"schedule": self.loop.schedule} if self.loop.schedule != "sequential" else {}) \
          | self._strategy_definition()

    def _strategy_definition(self) -> dict[str, Any]:
        """The strategy, where it is not the pair-wise search (so hashes of pair-wise sweeps
        written before strategies existed are unchanged); its stopping setting (iterations)
        left out, as max_passes is."""
        if self.strategy == "pairwise":
            return {}
        # settings added later are left out at their off value, so the hashes of sweeps
        # written before them are unchanged
        ls = {k: v for k, v in asdict(self.least_squares).items()
              if k != "iterations" and not (k in LATER_OFF and v == LATER_OFF[k])}
        return {"strategy": {"name": self.strategy, **ls}}

    def definition_hash(self) -> str:
        text = json.dumps(self.definition(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _file_hash(path: Path | None) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else ""


# least-squares settings added later, hashed only where not at their off value
LATER_OFF = {"surrogate_steps": 0, "prefit_rest_starts": 0, "prefit_rest_rank": "surrogate"}


TOP_KEYS = ("name", "reference", "start", "simulation", "criterion", "pairs", "loop", "batch",
            "output", "refine", "identify", "max_nodes")


def _check_size(ctx: Ctx, pairs, limit: int) -> None:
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
    ctx = Ctx(str(source), Path(base_dir) if base_dir is not None else Path.cwd())
    d = ctx.mapping(data, "", TOP_KEYS, required=("reference", "pairs"))
    name = ctx.string(d.get("name", Path(str(source)).stem), "name")
    if not isinstance(d["pairs"], list) or not d["pairs"]:
        raise ctx.error("pairs", "expected a non-empty list of pairs")
    pairs = tuple(parse_pair(ctx, p, f"pairs[{i}]") for i, p in enumerate(d["pairs"]))
    if not force:
        _check_size(ctx, pairs, ctx.number(d.get("max_nodes", MAX_NODES), "max_nodes", low=1,
                                           integer=True))
    config = SweepConfig(
        name=name,
        reference=parse_reference(ctx, d["reference"]),
        pairs=pairs,
        start=parse_start(ctx, d.get("start", "thesis_initial")),
        simulation=parse_simulation(ctx, d.get("simulation"), d.get("batch")),
        criterion=parse_criterion(ctx, d.get("criterion")),
        loop=parse_loop(ctx, d.get("loop")),
        output=Path(ctx.string(d.get("output", f"results/{name}"), "output")),
        source=Path(source) if base_dir is not None else None,
        refine=parse_refine(ctx, d.get("refine"), pairs),
        identify=parse_identify(ctx, d.get("identify", True)),
        **dict(zip(("strategy", "least_squares"), parse_strategy(ctx, d.get("loop")))))
    if config.loop.schedule == "concurrent":
        try:
            check_concurrent(config.pairs)
        except ValueError as err:
            raise ctx.error("loop.schedule", str(err)) from None
    problem = method_problem(config)
    if problem:
        raise ctx.error("simulation.method", problem)
    if config.refine is not None:     # refinement needs bounds (Table 3-5) for its transform
        unbounded = [n for n in config.refine.params if n not in params_lib.GRID_TABLE]
        if unbounded:
            raise ctx.error("refine.params", f"no Table 3-5 bounds for {unbounded}; list "
                            "bounded parameters explicitly")
    return config


def method_problem(config: SweepConfig) -> str | None:
    """Why `simulation.method` cannot serve this sweep, or None: a screen ranks the grids of
    the pair-wise search, and least squares asks for points, not grids."""
    if config.simulation.method == "screen" and config.strategy != "pairwise":
        return (f"screen ranks the grids of loop.strategy pairwise, not {config.strategy}'s "
                f"points (use method linear or time)")
    return None


def load_config(path: str | Path, force: bool = False) -> SweepConfig:
    """Read and validate a sweep YAML file (see docs/sweeps.md); `force` lifts `max_nodes`."""
    path = Path(path)
    data = read_yaml(path, "sweep file")
    return parse_config(data, source=path, base_dir=path.resolve().parent, force=force)


def with_overrides(config: SweepConfig, *, output: str | Path | None = None,
                   max_passes: int | None = None, schedule: str | None = None,
                   strategy: str | None = None) -> SweepConfig:
    """`config` with CLI overrides (output and max_passes keep the definition hash; a
    schedule or strategy changes the search path, so it changes the hash: give it its own
    output). A strategy named here takes its default settings."""
    if strategy is not None:
        if strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {strategy!r} (valid: {', '.join(STRATEGIES)})")
        if strategy != config.strategy:
            config = replace(config, strategy=strategy, least_squares=(
                LeastSquaresSettings() if strategy == "least_squares" else None))
        problem = method_problem(config)
        if problem:
            raise ValueError(f"strategy {strategy}: simulation.method {problem}")
    if output is not None:
        if not str(output).strip():    # Path("") is ".": the current folder, never meant
            raise ValueError("--out: empty path; name the output folder")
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
    return parse_simulation(Ctx(source, Path.cwd()), values, batch)

"""Sweep inputs: bounded YAML reading, the bundled parameter sets and grids, and the
error context every block parser checks its values with (`Ctx`).

Errors name the file, the key path and the problem, e.g.
``sweeps/demo.yaml: pairs[1].grid.Sp.resolution: ...`` (`ConfigError`).
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from mjx_shm import files
from mjx_shm.console import MAX_VALUE_CHARS, short
from mjx_shm.files import MAX_YAML_BYTES  # noqa: F401 - the sweep's limits, in one place
from mjx_shm.model import names, params as params_lib
from mjx_shm.search.grid import Axis


class ConfigError(ValueError):
    """A sweep definition is invalid (message: ``FILE: KEY.PATH: problem``)."""


# --- Bounded inputs (issue 25). ------------------------------------------------------

# Grid nodes per pass (all pairs, before refinement). sweeps/thesis_fine.yaml has 101,236;
# 1e6 is ~10 GPU-minutes per pass, and a 1e7 grid held ~4 GB of nodes without a word.
# `max_nodes:` in the YAML (or --force) raises it.
MAX_NODES = 1_000_000
MAX_TABLE_FACTOR = 1000         # `{table: N}`: Table 3-5 steps divided by at most this
MAX_PROBLEM_CHARS = 600         # an error's problem text (its quoted values: 200 each)


def read_yaml(path: str | Path, what: str = "file") -> Any:
    """`files.read_yaml` (size-limited, UTF-8, duplicate keys and aliases refused) with its
    errors as `ConfigError`s naming the file.

    Raises:
      FileNotFoundError: no such file. ConfigError: too large, not UTF-8, not YAML.
    """
    try:
        return files.read_yaml(path, what)
    except files.YamlError as err:
        raise ConfigError(str(err)) from None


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
    """A parameter file (`name: value` per line, e.g. a sweep's params.yaml), all 32 names
    (`model.params.complete`, the rule of every command, without a base: a sweep's file
    is never completed)."""
    data = read_yaml(path, "parameter file")
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of parameter name -> value")
    unknown = [k for k in data if k not in names.PARAM_INDEX]
    if unknown:
        hint = suggest(unknown[0], names.PARAM_NAMES)
        raise ConfigError(f"{path}: {short(unknown[0])}: unknown parameter{hint}")
    if any(n not in data for n in names.PARAM_NAMES):
        try:
            params_lib.complete(data, str(path), base_option=None)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    out = {}
    for n in names.PARAM_NAMES:
        v = data[n]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"{path}: {n}: expected a non-negative number, got {short(v)}")
        out[n] = float(v)
    return out


def suggest(word: str, choices) -> str:
    word = str(word)
    if len(word) > MAX_VALUE_CHARS:
        return ""
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


# --- The error context of the parsers. -----------------------------------------------

class Ctx:
    """File name and base folder for error messages and relative paths."""

    def __init__(self, file: str, base_dir: Path):
        self.file, self.base_dir = file, base_dir

    def error(self, path: str, problem: str) -> ConfigError:
        if len(problem) > MAX_PROBLEM_CHARS:          # a library's message quoting a value
            problem = problem[:MAX_PROBLEM_CHARS - 3] + "..."
        return ConfigError(f"{self.file}: {path or '(top level)'}: {problem}")

    def mapping(self, value, path: str, allowed: tuple[str, ...],
                required: tuple[str, ...] = ()) -> dict:
        if not isinstance(value, Mapping):
            raise self.error(path, f"expected a mapping with keys {', '.join(allowed)}, "
                                   f"got {type(value).__name__}")
        for key in value:
            if key not in allowed:
                raise self.error(join_path(path, key), f"unknown key{suggest(key, allowed)} "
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
                                   f"got {short(value)}")
        if low is not None and (value <= low if strict else value < low):
            raise self.error(path, f"must be {'>' if strict else '>='} {low:g}, got {short(value)}")
        return int(value) if integer else float(value)

    def optional_number(self, value, path: str, **kw) -> float | None:
        return None if value is None else self.number(value, path, **kw)

    def string(self, value, path: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str) or not value:
            raise self.error(path, f"expected a string, got {short(value)}")
        if choices is not None and value not in choices:
            raise self.error(path, f"unknown value {short(value)}{suggest(value, choices)} "
                                   f"(valid: {', '.join(choices)})")
        return value

    def boolean(self, value, path: str) -> bool:
        if not isinstance(value, bool):
            raise self.error(path, f"expected true or false, got {short(value)}")
        return value

    def param(self, value, path: str) -> str:
        if not isinstance(value, str) or value not in names.PARAM_INDEX:
            raise self.error(path, f"unknown parameter {short(value)}"
                                   f"{suggest(value, names.PARAM_NAMES)}")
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
            detail = err.args[0] if err.args else f"unknown parameter set {short(name)}"
            raise self.error(path, str(detail)) from None
        return name


def join_path(path: str, key) -> str:
    key = key if isinstance(key, str) and len(key) <= MAX_VALUE_CHARS else short(key)
    return f"{path}.{key}" if path else key


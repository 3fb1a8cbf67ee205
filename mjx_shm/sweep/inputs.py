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
import yaml

from mjx_shm.model import names, params as params_lib
from mjx_shm.search.grid import Axis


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
        raise ConfigError(f"{path}: {unknown[0]}: unknown parameter{hint}")
    if any(n not in data for n in names.PARAM_NAMES):
        try:
            params_lib.complete(data, str(path), base_option=None)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    out = {}
    for n in names.PARAM_NAMES:
        v = data[n]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"{path}: {n}: expected a non-negative number, got {v!r}")
        out[n] = float(v)
    return out


def suggest(word: str, choices) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


# --- The error context of the parsers. -----------------------------------------------

class Ctx:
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
            raise self.error(path, f"unknown value {value!r}{suggest(value, choices)} "
                                   f"(valid: {', '.join(choices)})")
        return value

    def boolean(self, value, path: str) -> bool:
        if not isinstance(value, bool):
            raise self.error(path, f"expected true or false, got {value!r}")
        return value

    def param(self, value, path: str) -> str:
        if not isinstance(value, str) or value not in names.PARAM_INDEX:
            raise self.error(path, f"unknown parameter {value!r}"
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
            detail = err.args[0] if err.args else f"unknown parameter set {name!r}"
            raise self.error(path, str(detail)) from None
        return name


def join_path(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


"""Reading and writing files the user names: bounded YAML, atomic writes, short messages.

Below every pipeline stage (as `console` is), so that each stage reads YAML and writes its
output files the same way (issue 32):
  * `load_yaml` / `read_yaml`: a safe loader that refuses duplicate keys and YAML aliases (a
    few hundred bytes of nested aliases expand to gigabytes), and files over `MAX_YAML_BYTES`;
  * `atomic_write`: a temporary file beside the target, then `os.replace`, which replaces a
    link at the target instead of writing through it; errors name the target; `own_folder`
    does the same for a subfolder of the output;
  * errors quote values with `console.short` (cut to 200 characters).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Callable

import yaml

from mjx_shm.console import short

# A sweep or parameter file is a few kB; 1 MiB is generous and a 50 MB file (which hung the
# pure-Python loader for minutes) is refused at once, naming the file (issue 25).
MAX_YAML_BYTES = 1 << 20
TEMP_FILE = re.compile(r"\..+\.tmp-\d+")   # `atomic_write`'s temporary names: .NAME.tmp-PID

class YamlError(ValueError):
    """A YAML file or text is not acceptable (message: ``WHERE: problem``)."""


# --- YAML. ---------------------------------------------------------------------------

_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # the C parser where built


class _Loader(_BaseLoader):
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
                None, None, f"duplicate key {short(key)} (first at line {seen[key] + 1}, again "
                            f"at line {mark.line + 1})", mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def _refuse_aliases(root: yaml.Node, where: str) -> None:
    """An alias (``*name``, ``<<: *name``) composes to a node met twice: refused at the first
    repeat, so the walk is bounded by the file's own nodes, never by their expansion."""
    seen, todo = set(), [root]
    while todo:
        node = todo.pop()
        if id(node) in seen:
            raise YamlError(f"{where}: YAML aliases (*name) are not accepted (the node anchored "
                            f"at line {node.start_mark.line + 1} is repeated); write the "
                            f"values out")
        seen.add(id(node))
        if isinstance(node, yaml.SequenceNode):
            todo.extend(node.value)
        elif isinstance(node, yaml.MappingNode):
            todo.extend(n for pair in node.value for n in pair)


def _one_line(err: yaml.YAMLError) -> str:
    """PyYAML's multi-line message as one line: problem (and context) at line L, column C."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if mark is None or problem is None:
        return " ".join(str(err).split())
    context = getattr(err, "context", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}"
    return f"{problem}{f' ({context})' if context else ''} at {where}"


def load_yaml(text: str, where: str = "<yaml>") -> Any:
    """Parse YAML text: safe types only, duplicate keys and aliases refused.

    Raises:
      YamlError: one line naming `where`, the problem and its line.
    """
    if len(text) > MAX_YAML_BYTES:
        raise YamlError(f"{where}: {len(text):,} characters, more than the {MAX_YAML_BYTES:,} "
                        f"a YAML input may have")
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _refuse_aliases(node, where)
        return loader.construct_document(node)
    except yaml.YAMLError as err:
        raise YamlError(f"{where}: not valid YAML: {_one_line(err)}") from None
    except RecursionError:
        raise YamlError(f"{where}: nested too deeply") from None
    finally:
        loader.dispose()


def read_yaml(path: str | os.PathLike, what: str = "file") -> Any:
    """Parse a YAML file: size-limited, UTF-8, as `load_yaml`; errors name the file.

    Raises:
      FileNotFoundError: no such file. YamlError: too large, not UTF-8, not acceptable YAML.
    """
    path = Path(path)
    if path.is_dir():
        raise YamlError(f"{what} {str(path)!r} is a folder, not a file")
    if not path.is_file():
        raise FileNotFoundError(f"{what} {str(path)!r} not found")
    size = path.stat().st_size
    if size > MAX_YAML_BYTES:
        raise YamlError(f"{path}: {size:,} bytes, larger than the {MAX_YAML_BYTES:,} bytes a "
                        f"{what} may have; is it the right file?")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise YamlError(f"{path}: not UTF-8 text (byte {err.start}, line {line})") from None
    return load_yaml(text, str(path))


# --- Writing. ------------------------------------------------------------------------

def check_target(path: str | os.PathLike, suffixes: tuple[str, ...] = (),
                 what: str = "--out") -> Path:
    """Read-only checks of a file a command is about to write, before it computes anything:
    a name (not empty, not a folder), one of `suffixes` (lower case, e.g. (".parquet",
    ".csv"); () for any) and a writable folder to hold it. Returns it as a Path.

    Raises:
      ValueError: one line naming `what`, the path and the problem.
    """
    if not str(path).strip():
        raise ValueError(f"{what}: empty path; name the file to write")
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{what} {str(p)!r} is a folder; name a file in it, e.g. "
                         f"{str(p / ('out' + (suffixes[0] if suffixes else '')))!r}")
    if suffixes and p.suffix.lower() not in suffixes:
        raise ValueError(f"{what} {str(p)!r}: unknown file type {p.suffix or '(none)'!r}; "
                         f"use {' or '.join(suffixes)}")
    for parent in p.parents:
        if parent.is_symlink() and not parent.exists():
            raise ValueError(f"{what} {str(p)!r}: {str(parent)!r} is a link to "
                             f"{os.readlink(parent)!r}, which does not exist")
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{what} {str(p)!r}: {str(parent)!r} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise ValueError(f"{what} {str(p)!r}: folder {str(parent)!r} is not writable")
            break
    return p


def path_error(err: OSError, path: str | os.PathLike) -> OSError:
    """`err` as an OSError of the same kind whose filename is `path` (the file the user
    knows, not a temporary one) and whose text is the system's short reason."""
    reason = os.strerror(err.errno) if err.errno else (str(err) or type(err).__name__)
    return OSError(err.errno, reason, os.fspath(path))   # OSError(errno, ...) picks the subclass


def own_folder(path: str | os.PathLike) -> Path:
    """`path` made as a folder of its own: a link there (planted, say, ``plots -> ~``) is
    removed first, so that what is written into it stays inside the output folder."""
    path = Path(path)
    if path.is_symlink():
        path.unlink()
    path.mkdir(parents=True, exist_ok=True)
    return path


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> None:
    """`write(tmp)` then `os.replace(tmp, path)`: readers see the old or the new file, and a
    link at `path` is replaced by the file, never written through. A file or link left at the
    temporary name (a killed run's, or planted) is removed first.

    Raises:
      OSError: naming `path` (disk full, permission, ...); no temporary file is left.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.unlink(missing_ok=True)
        write(tmp)
        os.replace(tmp, path)
    except OSError as err:
        raise path_error(err, path) from None
    finally:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass

"""The import graph of mjx_shm, built from the source with `ast` (issue 34).

(a) No import circles between the modules of mjx_shm, counting every import statement: at
    module level and inside functions alike (an import hidden in a function still closes a
    circle, it only defers it). An edge goes to the module an import names: `from p import m`
    to `p.m` where that is a module, else to the package `p` (its __init__.py); the package
    __init__ that Python runs on the way is not an edge of its own.
(b) No import of a project module inside a function, outside the command-line modules (the
    `commands.py` of each stage, cli.py, __main__.py), except `FUNCTION_IMPORT_ALLOW_LIST`,
    each entry with its reason. Outside a CLI's start-up path such imports hide the structure
    and the circles.
(c) In the command-line modules, where a function-level import keeps start-up light, each
    says why in a comment: on its own line, or on the line that opens its group of imports.
(d) No module outside the command line imports a command-line module: a command module holds
    no computation another module needs (the plot stage's command module registers its report
    with the sweep's, CLI to CLI).

The scanners are checked on sources written here (every import form, a known circle), so
the checks can fail. Exact: no tolerance.
"""

from __future__ import annotations

import ast
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mjx_shm"

# (module, imported module): why the import waits for the call.
FUNCTION_IMPORT_ALLOW_LIST: dict[tuple[str, str], str] = {
    ("mjx_shm.simulate.settings", "mjx_shm.simulate.engines.rollout"):
        "SimSettings imports no JAX, so a sweep YAML or a command line is checked into "
        "settings without starting JAX; sim_config builds the engine's SimConfig on demand",
    ("mjx_shm.plot.reproduction.variants", "mjx_shm.simulate.engines.mujoco_c"):
        "a reproduction worker process imports this module before its initializer sets "
        "JAX_PLATFORMS=cpu and one thread, and JAX reads them when it is first imported",
    ("mjx_shm.plot.reproduction.variants", "mjx_shm.simulate.engines.rollout"):
        "as for mujoco_c: JAX loads in the worker only after _worker_init",
}


def _is_cli(module: str) -> bool:
    return module in ("mjx_shm.cli", "mjx_shm.__main__") or module.endswith(".commands")


def _modules(package: Path = PACKAGE) -> dict[str, Path]:
    """{dotted module name: path} of every .py file under `package`."""
    found = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def _imports(source: str, module: str, known: set[str], is_package: bool = False):
    """[(imported module, line, inside a function)] of every import of a module in `known`
    in `source` (the text of `module`)."""
    tree = ast.parse(source)
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}

    def in_function(node) -> bool:
        while node in parents:
            node = parents[node]
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                return True
        return False

    def resolve(name: str) -> str | None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        return name or None

    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:                         # relative: from the module's package
                pkg = module.split(".")
                pkg = pkg if is_package else pkg[:-1]
                pkg = pkg[:len(pkg) - node.level + 1]
                base = ".".join(pkg + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                     for a in node.names]
        else:
            continue
        for name in names:
            target = resolve(name)
            if target is not None and target != module:
                found.append((target, node.lineno, in_function(node)))
    return found


def _graph(package: Path = PACKAGE):
    """({module: {imported modules}}, {module: [(imported, line, in_function)]})."""
    mods = _modules(package)
    known = set(mods)
    found = {m: _imports(p.read_text(), m, known, p.name == "__init__.py")
             for m, p in mods.items()}
    return {m: {t for t, _, _ in imps} for m, imps in found.items()}, found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each as a list
    of modules, and every module importing itself."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _has_reason(lines: list[str], lineno: int) -> bool:
    """A comment on the import's line, or on the line that opens its group of imports."""
    i = lineno - 1
    if "#" in lines[i]:
        return True
    while i > 0 and lines[i - 1].strip().startswith(("from ", "import ")):
        i -= 1
    return i > 0 and "#" in lines[i - 1]


def test_scanner_sees_every_form():
    known = {"p", "p.a", "p.b", "p.sub", "p.sub.c"}
    source = ("import p.a\nfrom p import b, name\nfrom p.sub.c import f\nimport os\n"
              "def g():\n    from . import b\n    from .sub import c\n"
              "class K:\n    def m(self):\n        import p.sub\n")
    got = _imports(source, "p.a", known)
    assert sorted(got) == [("p", 2, False), ("p.b", 2, False), ("p.b", 6, True),
                           ("p.sub", 10, True), ("p.sub.c", 3, False), ("p.sub.c", 7, True)]


def test_cycle_finder_finds_a_known_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}}
    assert _cycles(graph) == [["a", "b", "c"], ["e"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_reason_comment_rule():
    lines = ["def f():", "    # at call time: JAX", "    from x import a", "    from x import b",
             "    from y import c", "", "    from z import d  # why", "    from w import e"]
    assert [_has_reason(lines, n) for n in (3, 4, 5, 7, 8)] == [True, True, True, True, False]


def test_no_import_circles():
    graph, _ = _graph()
    assert len(graph) > 50, "the scan found too few modules"
    cycles = _cycles(graph)
    assert not cycles, "import circles (move the shared code into a module both import):\n" + (
        "\n".join(" <-> ".join(c) for c in cycles))


def test_no_project_imports_inside_functions_outside_the_cli():
    _, found = _graph()
    inside = {(m, t): line for m, imps in found.items() if not _is_cli(m)
              for t, line, in_function in imps if in_function}
    new = sorted(set(inside) - set(FUNCTION_IMPORT_ALLOW_LIST))
    assert not new, ("project imports inside functions (import at module level, or add the "
                     "pair to FUNCTION_IMPORT_ALLOW_LIST with its reason):\n"
                     + "\n".join(f"{m}:{inside[(m, t)]} imports {t}" for m, t in new))
    assert all(len(reason) > 20 for reason in FUNCTION_IMPORT_ALLOW_LIST.values())
    stale = sorted(set(FUNCTION_IMPORT_ALLOW_LIST) - set(inside))
    if stale:
        warnings.warn(f"FUNCTION_IMPORT_ALLOW_LIST entries no longer needed: {stale}")


def test_cli_function_imports_say_why():
    mods = _modules()
    _, found = _graph()
    silent = []
    for m, imps in found.items():
        if not _is_cli(m):
            continue
        lines = mods[m].read_text().splitlines()
        silent += [f"{m}:{line} imports {t}" for t, line, in_function in imps
                   if in_function and not _has_reason(lines, line)]
    assert not silent, ("function-level imports in command-line modules without a reason "
                        "comment:\n" + "\n".join(silent))


def test_no_module_imports_a_command_module():
    graph, _ = _graph()
    bad = sorted(f"{m} imports {t}" for m, targets in graph.items() if not _is_cli(m)
                 for t in targets if _is_cli(t))
    assert not bad, ("a command-line module imported by the stage (move what it needs into "
                     "the stage):\n" + "\n".join(bad))

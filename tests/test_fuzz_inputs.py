"""A generated fuzz of bad inputs (issue 32): sweep files, reference tables, parameter files
and command-line options, each refused with exit 2 in at most one line (no traceback),
nothing written, nothing simulated.

The cases are generated from tables below: every key of a valid sweep definition given
values of the wrong type, sign or range; YAML and text that is no acceptable YAML; a valid
reference table with each column broken in turn; parameter files broken value by value;
and each command's options given bad values. Reference: the valid inputs the cases are made
from are accepted (the first test), so every refusal is the broken part's.

Fast: `cli.main` in-process (no interpreter per case), the simulator and the evaluator
(its backend) replaced by stand-ins that fail the test if a case reaches them; a few
seconds for all.
"""

import copy
import functools
import io
import json
import math
import os
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import small_sweep
from mjx_shm import cli
from mjx_shm.model import names, params as params_lib
from mjx_shm.simulate import simulation
from mjx_shm.sweep import runner

MIN_CASES = 200                  # the issue's "at least 200 bad inputs"
BASE = small_sweep("fuzz", 1)    # valid: 12 nodes, a synthetic reference, 12 s records
SWEEP_ARGS = ["--no-progress", "--no-report"]

# --- Sweep files: (key path, bad values). ---------------------------------------------------

NAN, INF = float("nan"), float("inf")
BAD_VALUES = [
    (("name",), [1, [], {}, "", None, True]),
    (("output",), [1, [], "", None, {}]),
    (("max_nodes",), [0, -5, 1.5, "many", True, 3]),
    (("start",), ["no_such_set", 1, [], {"set": "nope"}, {"values": {"Sp": 1}},
                  {"set": "thesis_grid", "values": {"Nope": 1}},
                  {"set": "thesis_grid", "values": {"Sp": -1}},
                  {"set": "thesis_grid", "values": {"Sp": "stiff"}},
                  {"set": "thesis_grid", "values": []}, {"file": "missing.yaml"},
                  {"set": "thesis_grid", "file": "p.yaml"}, {"set": "thesis_grid", "bogus": 1}]),
    (("reference",), ["x", 1, [], {}, None, {"synthetic": {"params": "nope"}},
                      {"synthetic": {"seed": 1.5}}, {"synthetic": {"params": "thesis_grid",
                                                                   "extra": 1}},
                      {"file": "missing.csv"}, {"file": 1},
                      {"file": "ref.csv", "synthetic": {"params": "thesis_grid"}}]),
    (("simulation", "timestep"), [0, -0.001, "1ms", None, [], True, NAN, INF, 1.0, 0.003]),
    (("simulation", "duration"), [0, -1, "long", None, [], 0.5, 1.0e9, INF, NAN]),
    (("simulation", "sample_rate"), [0, -50, 7, 10, "x", None, INF]),
    (("simulation", "settle_time"), [-1, "x", None, NAN, []]),
    (("simulation", "signal_seed"), [1.5, "x", None, [], True]),
    (("simulation", "backend"), ["gpu", 1, "", None]),
    (("simulation", "ensemble"), [0, -1, 1.5, "x", 7]),
    (("simulation", "ensemble_transient"), [-1, "x"]),
    (("simulation", "bogus"), [1]),
    (("simulation",), ["x", 1, []]),
    (("batch",), ["x", {"chunk_size": 0}, {"chunk_size": 1.5}, {"devices": 0}, {"bogus": 1}]),
    (("criterion",), ["nope", 1, {"name": "nope"}, {"name": "new", "g_ref": 1},
                      {"name": "original", "g_ref": -1}, {"g_ref": 1}, []]),
    (("loop", "strategy"), ["nope", 1]),
    (("loop", "max_passes"), [0, -1, 1.5, "x"]),
    (("loop", "abs_tol"), [-1, "x"]),
    (("loop", "rel_tol"), [-1, "x"]),
    (("loop", "schedule"), ["parallel", 1]),
    (("loop", "bogus"), [1]),
    (("loop",), ["x", []]),
    (("pairs",), [[], "x", None, {}, [1], [[]]]),
    (("pairs", 0, "motion"), ["sideways", 1, None]),
    (("pairs", 0, "params"), [["Sp"], ["Sp", "Nope"], "Sp", [1, 2], ["Sp", "Ds", "Sto"]]),
    (("pairs", 0, "grid"), ["x", {}, 1]),
    (("pairs", 0, "grid", "Sp"), ["x", 1, {"values": []}, {"values": ["a"]},
                                  {"lower": 1, "upper": 0, "resolution": 1},
                                  {"lower": 0, "upper": 1e6, "resolution": 0},
                                  {"lower": 0, "upper": 1e6, "resolution": -1},
                                  {"lower": 0, "upper": 10}, {"values": [1], "lower": 0},
                                  {"table": 0}, {"table": 10 ** 6}, {"bogus": 1}]),
    (("pairs", 0, "bogus"), [1]),
    (("identify",), ["x", 1, {"bogus": 1}, {"excitation_draws": -1}]),
    (("refine",), ["x", 1, {"bogus": 1}]),
    (("bogus",), [1]),
]

# Whole files that are no acceptable sweep definition (name -> bytes).
BAD_TEXTS = {
    "a list": b"- 1\n- 2\n",
    "a scalar": b"42\n",
    "empty": b"",
    "null": b"null\n",
    "duplicate key": yaml.safe_dump(BASE).encode() + b"name: again\n",
    "tab indentation": b"name: x\nsimulation:\n\tduration: 12\n",
    "unclosed bracket": b"pairs: [1, 2\n",
    "not UTF-8": yaml.safe_dump(BASE).encode() + b"# caf\xe9\n",
    "binary": bytes(range(256)) * 4,
    "too large": yaml.safe_dump(BASE).encode() + b"#" * (1 << 20) + b"\n",
    "alias": yaml.safe_dump(BASE).encode() + b"x: &a 1\ny: *a\n",
    "merge key": b"base: &b {a: 1}\nother:\n  <<: *b\n",
    "python tag": b"name: !!python/object/apply:os.system ['echo hi']\n",
    "deep nesting": b"a: " + b"[" * 5000 + b"]" * 5000 + b"\n",
}


def _edit(path, value) -> dict:
    d = copy.deepcopy(BASE)
    target = d
    for key in path[:-1]:
        target = target.setdefault(key, {}) if isinstance(key, str) else target[key]
    target[path[-1]] = value
    return d


def _label(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# --- Reference tables: a valid one, broken column by column. --------------------------------

def _reference() -> pd.DataFrame:
    f = np.round(np.arange(0.1, 12.01, 0.1), 10)
    rows = [{"motion": m, "segment": s, "dof": dof, "freq_hz": x, "gain": 1.0,
             "coherence": 0.9}
            for m in names.MOTIONS for s in names.RESPONSE_SEGMENTS for dof in names.DOFS
            for x in f]
    return pd.DataFrame(rows)


def _broken_references() -> dict:
    ref = _reference()
    out = {}
    for col in ("motion", "segment", "dof", "freq_hz", "gain"):
        out[f"no {col} column"] = ref.drop(columns=col)
    for col, values in (("gain", [-1.0, NAN, INF, "high"]), ("freq_hz", [-0.1, NAN, "low"]),
                        ("motion", ["sideways"]), ("segment", ["neck"]), ("dof", ["w"]),
                        ("coherence", ["x"])):
        for v in values:
            bad = ref.copy()
            bad[col] = bad[col].astype(object)
            bad.loc[7, col] = v
            out[f"{col} {v!r}"] = bad
    out["duplicate row"] = pd.concat([ref, ref.iloc[:1]])
    out["no rows"] = ref.iloc[:0]
    out["no lateral"] = ref[ref["motion"] != "lateral"]
    out["no head z"] = ref[~((ref["segment"] == "head") & (ref["dof"] == "z"))]
    out["band not covered"] = ref[ref["freq_hz"] < 4.0]
    return out


def _reference_cases() -> list:
    cases = []
    for label, table in _broken_references().items():
        files = {"ref.csv": table.to_csv(index=False).encode(),
                 "s.yaml": yaml.safe_dump(_edit(("reference",), {"file": "ref.csv"})).encode()}
        cases.append((f"reference: {label}", files, ["sweep", "s.yaml", *SWEEP_ARGS]))
    for label, data, name in (("not CSV", bytes(range(256)), "ref.csv"),
                              ("not parquet", b"motion,gain\n", "ref.parquet"),
                              ("unknown suffix", b"motion,gain\n", "ref.txt")):
        files = {name: data,
                 "s.yaml": yaml.safe_dump(_edit(("reference",), {"file": name})).encode()}
        cases.append((f"reference: {label}", files, ["sweep", "s.yaml", *SWEEP_ARGS]))
    return cases


# --- Parameter files: for a sweep's start and for simulate --params. ------------------------

def _broken_param_files() -> dict:
    good = params_lib.get_set("thesis_grid").to_yaml()
    out = {}
    for name, values in (("Sp", ["-1", "stiff", ".nan", ".inf", "[1, 2]", "{a: 1}", "true"]),
                         ("Dwx", ["-0.5", "''"])):
        for v in values:
            out[f"{name}: {v}"] = "".join(
                f"{name}: {v}\n" if line.startswith(f"{name}:") else line + "\n"
                for line in good.splitlines()).encode()
    out["unknown name"] = (good + "Nope: 1\n").encode()
    out["duplicate name"] = (good + "Sp: 1\n").encode()
    out["a list"] = b"- Sp\n- 1\n"
    out["a scalar"] = b"95000\n"
    out["alias"] = ("x: &a 1\n" + good).encode().replace(b"\nSp: ", b"\nSp: *a #", 1)
    out["not UTF-8"] = good.encode() + b"# \xff\n"
    out["not YAML"] = b"Sp: [1\n"
    return out


def _param_cases() -> list:
    cases = []
    for label, data in _broken_param_files().items():
        sweep = yaml.safe_dump(_edit(("start",), {"file": "p.yaml"})).encode()
        cases.append((f"start file: {label}", {"p.yaml": data, "s.yaml": sweep},
                      ["sweep", "s.yaml", *SWEEP_ARGS]))
        cases.append((f"simulate --params: {label}", {"p.yaml": data},
                      ["simulate", "--params", "p.yaml", "--motion", "vertical", "--out",
                       "ts.parquet"]))
    partial = "".join(f"{n}: 1.0\n" for n in names.PARAM_NAMES[:5]).encode()
    cases.append(("start file: 5 of 32 names", {"p.yaml": partial, "s.yaml": yaml.safe_dump(
        _edit(("start",), {"file": "p.yaml"})).encode()}, ["sweep", "s.yaml", *SWEEP_ARGS]))
    return cases


# --- Command-line options. -------------------------------------------------------------------

def _option_cases() -> list:
    good = {"s.yaml": yaml.safe_dump(BASE).encode()}
    sim = ["simulate", "--motion", "vertical", "--out", "ts.parquet"]
    argvs = [
        [], ["no-such-command"], ["--bogus"],
        ["sweep"], ["sweep", "missing.yaml"], ["sweep", "."], ["sweep", "s.yaml", "--bogus"],
        ["sweep", "s.yaml", "--max-passes", "x"], ["sweep", "s.yaml", "--max-passes", "0"],
        ["sweep", "s.yaml", "--max-passes", "-2"], ["sweep", "s.yaml", "--schedule", "x"],
        ["sweep", "s.yaml", "--strategy", "x"], ["sweep", "s.yaml", "--out", ""],
        ["sweep", "s.yaml", "--num-processes", "x"],
        ["simulate"], ["simulate", "--motion", "sideways", "--out", "ts.parquet"],
        ["simulate", "--motion", "vertical"], sim + ["--duration", "-1"],
        sim + ["--duration", "0"], sim + ["--duration", "nan"], sim + ["--duration", "x"],
        sim + ["--duration", "1e9"], sim + ["--timestep", "0"], sim + ["--timestep", "-1"],
        sim + ["--timestep", "0.003"], sim + ["--sample-rate", "0"], sim + ["--sample-rate", "7"],
        sim + ["--settle-time", "-1"], sim + ["--seed", "1.5"], sim + ["--backend", "gpu"],
        sim + ["--params", "no_such_set"], sim + ["--params", "missing.yaml"],
        sim + ["--signal-csv", "missing.csv"],
        ["simulate", "--motion", "vertical", "--out", "."],
        ["simulate", "--motion", "vertical", "--out", "ts.txt"],
        ["simulate", "--motion", "vertical", "--out", "s.yaml/ts.parquet"],
        ["gains"], ["gains", "missing.parquet", "--out", "g.parquet"],
        ["gains", "s.yaml", "--out", "g.parquet"], ["gains", "s.yaml", "--out", "g.txt"],
        ["gains", "s.yaml", "--out", "g.parquet", "--motion", "up"],
        ["gains", "s.yaml", "--out", "g.parquet", "--nperseg-seconds", "x"],
        ["params"], ["params", "no_such_set"],
        ["render", "--out", "m.png", "--width", "0"],
        ["render", "--out", "m.png", "--height", "-5"],
        ["render", "--out", "m.png", "--width", "1e5"],
        ["render", "--out", "m.png", "--camera", "x"], ["render", "--out", "m.jpg"],
        ["render", "--out", "."], ["render", "--out", "m.png", "--backrest", "none"],
        ["render", "--out", "m.png", "--params", "no_such_set"],
        ["reference"], ["reference", "synth", "--out", "r.txt"],
        ["reference", "synth", "--out", "."], ["reference", "synth", "--out", "r.csv", "--timestep",
                                               "0"],
        ["reference", "synth", "--out", "r.csv", "--sweep", "missing.yaml"],
        ["plot", "missing"], ["plot", "."], ["plot", ".", "--surfaces", "x"],
        ["refine", "missing.yaml"], ["recover"], ["recover", "--sweep", "missing.yaml"],
        ["identify"], ["identify", "--sweep", "missing.yaml"],
        ["comfort", "--road", "Z"], ["comfort", "--sweep", "missing.yaml"],
        ["reproduce", "--workers", "0"],
    ]
    return [(f"argv {' '.join(a) or '(none)'}", good, a) for a in argvs]


def _sweep_cases() -> list:
    cases = []
    for path, values in BAD_VALUES:
        for value in values:
            data = yaml.safe_dump(_edit(path, value), allow_unicode=True).encode()
            label = ".".join(map(str, path))
            cases.append((f"sweep {label}: {_label(value)}", {"s.yaml": data},
                          ["sweep", "s.yaml", *SWEEP_ARGS]))
    for label, data in BAD_TEXTS.items():
        cases.append((f"sweep text: {label}", {"s.yaml": data}, ["sweep", "s.yaml", *SWEEP_ARGS]))
    return cases


CASES = _sweep_cases() + _reference_cases() + _param_cases() + _option_cases()


# --- The checks. ------------------------------------------------------------------------------

class Reached(BaseException):
    """A case got past every check, to the evaluator or a simulation."""


def _reach(what):
    def stand_in(*args, **kwargs):
        raise Reached(what)
    return stand_in


@pytest.fixture
def guarded(monkeypatch):
    """No case may reach the evaluator or a simulation. The parser is built once (argparse
    takes most of a case's time building it; `parse_args` makes a new namespace each time)."""
    monkeypatch.setattr(runner, "build_default_evaluator", _reach("the evaluator"))
    monkeypatch.setattr(simulation, "make_backend", _reach("a simulator"))
    monkeypatch.setattr(cli, "build_parser", functools.cache(cli.build_parser))


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None
            for p in sorted(folder.rglob("*"))}


def _run(tmp: Path, files: dict, argv: list) -> tuple[int, str, str]:
    for name, data in files.items():
        (tmp / name).write_bytes(data)
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            code = cli.main(list(argv))
        except SystemExit as stop:
            code = stop.code
        except Reached as reached:
            code = f"reached {reached}"
    return code, out.getvalue(), err.getvalue()


def test_there_are_enough_cases_and_the_valid_inputs_pass_the_checks(tmp_path, monkeypatch):
    assert len(CASES) >= MIN_CASES, len(CASES)
    assert len({name for name, _, _ in CASES}) == len(CASES)        # each its own
    monkeypatch.chdir(tmp_path)
    # the unbroken inputs get past every check, to the evaluator
    reached = []
    monkeypatch.setattr(runner, "build_default_evaluator",
                        lambda cfg: reached.append(cfg) or (_ for _ in ()).throw(
                            KeyboardInterrupt()))
    table = _reference().to_csv(index=False).encode()
    good = params_lib.get_set("thesis_grid").to_yaml().encode()
    for files in ({"s.yaml": yaml.safe_dump(BASE).encode()},
                  {"ref.csv": table, "s.yaml": yaml.safe_dump(
                      _edit(("reference",), {"file": "ref.csv"})).encode()},
                  {"p.yaml": good, "s.yaml": yaml.safe_dump(
                      _edit(("start",), {"file": "p.yaml"})).encode()}):
        code, _, err = _run(tmp_path, files, ["sweep", "s.yaml", "--out", "o", *SWEEP_ARGS])
        assert code == 130, err
    assert len(reached) == 3
    assert math.isfinite(params_lib.Params.from_yaml(tmp_path / "p.yaml").Sp)


def test_every_bad_input_is_refused_in_one_line_writing_nothing(tmp_path, monkeypatch,
                                                                 guarded):
    failures = []
    for k, (name, files, argv) in enumerate(CASES):
        case = tmp_path / f"case{k}"
        case.mkdir()
        monkeypatch.chdir(case)
        for fname, data in files.items():
            (case / fname).write_bytes(data)
        before = _snapshot(case)
        code, out, err = _run(case, {}, argv)
        lines = err.strip().splitlines()
        problems = [what for what, bad in (
            (f"exit {code}", code != 2), (f"{len(lines)} lines", len(lines) > 1),
            ("traceback", "Traceback" in err), ("stdout", out.strip() != ""),
            ("wrote files", _snapshot(case) != before)) if bad]
        if problems:
            failures.append(f"{name}: {', '.join(problems)}: {err.strip()[:300]!r}")
    assert not failures, "\n".join(failures)

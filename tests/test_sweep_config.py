"""Sweep YAML: the bundled sweeps load; errors name the file, the key path and the problem."""

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from mjx_shm.model import names, params
from mjx_shm.sweep import config as config_lib
from mjx_shm.sweep.config import ConfigError, load_config, parse_config, with_overrides

ROOT = Path(__file__).resolve().parents[1]
BASE = {
    "name": "t",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 1, "noise": 0.05}},
    "start": "thesis_initial",
    "simulation": {"duration": 12.0, "sample_rate": 50.0, "settle_time": 1.5},
    "criterion": "new",
    "pairs": [
        {"motion": "vertical", "params": ["Sp", "Ds"],
         "grid": {"Sp": {"lower": 80000, "upper": 100000, "resolution": 10000},
                  "Ds": {"lower": 0, "upper": 1500, "resolution": 750}}},
        {"motion": "fore_aft", "stiffness": "Sto", "damping": "Dsb", "grid": "table"},
    ],
    "loop": {"strategy": "pairwise", "max_passes": 2, "rel_tol": None},
}
TABLE_3_3 = ["Swt/Dwt", "Sp/Ds", "Sth/Dss", "Shy/Dhy", "Swy/Dwy", "Stry/Dtry", "Sto/Dsb",
             "Sny/Dny", "Swx/Dwx", "Swz/Dwz", "Strx/Dtrx", "Strz/Dtrz", "Shx/Dhx", "Shz/Dhz",
             "Snx/Dnx", "Snz/Dnz"]


def write(tmp_path, data, name="bad.yaml"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def edit(**changes):
    d = copy.deepcopy(BASE)
    for path, value in changes.items():
        *head, last = path.split("__")
        node = d
        for k in head:
            node = node[int(k)] if isinstance(node, list) else node[k]
        if value is KeyError:
            del node[last]
        else:
            node[last] = value
    return d


def test_thesis_sweep():
    c = load_config(ROOT / "sweeps" / "thesis.yaml")
    assert [g.label for g in c.pairs] == TABLE_3_3 and len(c.pairs) == 16
    assert [g.motion for g in c.pairs] == ["vertical"] * 3 + ["fore_aft"] * 5 + ["lateral"] * 8
    sizes = {g.label: g.size for g in c.pairs}
    assert sizes["Sp/Ds"] == 9 * 9 and sizes["Swt/Dwt"] == 5 * 9 and sizes["Swy/Dwy"] == 19 * 5
    assert c.n_nodes == sum(len(params.grid_values(s)) * len(params.grid_values(d))
                            for s, d in (g.names for g in c.pairs))
    assert c.criterion.name == "original" and c.simulation.timestep == 0.001
    assert c.simulation.duration == 40.0 and c.reference.synthetic.params == "thesis_grid"
    assert c.loop.max_passes == 5 and c.loop.rel_tol == 0.01
    np.testing.assert_array_equal(c.start_theta(), params.get_set("thesis_initial").to_array())


def test_demo_sweep():
    c = load_config(ROOT / "sweeps" / "demo.yaml")
    assert [g.motion for g in c.pairs] == ["vertical", "fore_aft", "lateral"]
    assert all(g.shape == (3, 3) for g in c.pairs) and c.n_nodes == 27
    assert c.loop.max_passes == 2 and c.loop.abs_tol is None and c.loop.rel_tol is None
    assert c.criterion.name == "new" and c.reference.synthetic is not None
    assert c.simulation.duration <= 15 and c.output == Path("results/demo")


def test_defaults_and_reordering(tmp_path):
    d = edit(pairs__1__stiffness="Dsb", pairs__1__damping="Sto")     # damping first
    c = load_config(write(tmp_path, d, "ok.yaml"))
    assert c.pairs[1].names == ("Sto", "Dsb")
    assert c.pairs[1].stiffness.values == tuple(params.grid_values("Sto"))
    assert c.simulation.timestep == 0.001 and c.simulation.chunk_size == 128
    assert c.output == Path("results/t") and c.loop.max_passes == 2


@pytest.mark.parametrize("changes, where, text", [
    ({"simulation__duraton": 3.0}, "simulation.duraton", "did you mean 'duration'"),
    ({"pair": []}, "pair", "did you mean 'pairs'"),
    ({"pairs__0__grid__Sp__resolutoin": 5}, "pairs[0].grid.Sp.resolutoin",
     "did you mean 'resolution'"),
    ({"pairs__0__grid__Sp__upper": 50000}, "pairs[0].grid.Sp.upper", "reversed bounds"),
    ({"pairs__0__grid__Ds__lower": -250}, "pairs[0].grid.Ds.lower", "negative"),
    ({"pairs__0__grid__Sp__resolution": 3000}, "pairs[0].grid.Sp.resolution", "does not divide"),
    ({"pairs__0__grid__Sp__resolution": 0}, "pairs[0].grid.Sp.resolution", "positive"),
    ({"pairs__0__params": ["Sx", "Ds"]}, "pairs[0].params[0]",
     "unknown parameter 'Sx'; did you mean"),
    ({"pairs__1__damping": "Dwt"}, "pairs[1]", "Sto pairs with Dsb"),
    ({"pairs__0__motion": "vertikal"}, "pairs[0].motion", "did you mean 'vertical'"),
    ({"criterion": "nw"}, "criterion", "did you mean 'new'"),
    ({"criterion": {"name": "new", "g_ref": 1.0}}, "criterion.g_ref", "original criterion only"),
    ({"start": "thesis_final"}, "start", "unknown parameter set"),
    ({"start": {"set": "thesis_initial", "values": {"Sp": -1}}}, "start.values.Sp", ">= 0"),
    ({"simulation__sample_rate": 300.0}, "simulation.sample_rate", "divided by an integer"),
    ({"simulation__sample_rate": 10.0}, "simulation.sample_rate", "criterion band"),
    ({"loop__max_passes": 0}, "loop.max_passes", ">= 1"),
    ({"pairs__0__grid__Ds": KeyError}, "pairs[0].grid", "no grid for Ds"),
    ({"reference": {"synthetic": {}, "file": "x.parquet"}}, "reference", "exactly one"),
    ({"loop__schedule": "paralel"}, "loop.schedule", "unknown value 'paralel'"),
    ({"pairs__1__grid": {"table": 0}}, "pairs[1].grid.table", ">= 1"),
    ({"pairs__1__grid": {"table": 2.5}}, "pairs[1].grid.table", "integer"),
    ({"pairs__0__grid__Sp": {"table": 10, "lower": 1}}, "pairs[0].grid.Sp.lower",
     "unknown key (valid: table)"),
])
def test_errors_name_file_and_key(tmp_path, changes, where, text):
    with pytest.raises(ConfigError) as err:
        load_config(write(tmp_path, edit(**changes)))
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path / 'bad.yaml'}: {where}: "), msg
    assert text in msg, msg


def test_allow_any_pair(tmp_path):
    d = edit(pairs__1__damping="Dwt")
    d["pairs"][1]["allow_any_pair"] = True
    d["pairs"][1]["grid"] = {"Sto": "table", "Dwt": {"values": [0, 5]}}
    assert load_config(write(tmp_path, d)).pairs[1].names == ("Sto", "Dwt")


def test_reference_file_lookup(tmp_path, monkeypatch):
    sweeps, elsewhere = tmp_path / "sweeps", tmp_path / "elsewhere"
    sweeps.mkdir(), elsewhere.mkdir()
    d = edit(reference={"file": "gains.parquet"})
    path = write(sweeps, d, "s.yaml")
    monkeypatch.chdir(elsewhere)
    with pytest.raises(FileNotFoundError) as err:
        load_config(path)
    msg = str(err.value)
    assert str(path) in msg and "reference.file" in msg
    assert "YAML file's folder" in msg and "current directory" in msg
    (elsewhere / "gains.parquet").write_bytes(b"x")
    assert "current directory" in load_config(path).reference.found_via
    (sweeps / "gains.parquet").write_bytes(b"y")                 # the YAML's folder wins
    c = load_config(path)
    assert c.reference.file == sweeps / "gains.parquet" and "YAML" in c.reference.found_via


def test_start_from_params_file(tmp_path):
    p = tmp_path / "params.yaml"
    p.write_text(params.get_set("thesis_grid").to_yaml(header="a previous result"))
    c = load_config(write(tmp_path, edit(start={"file": str(p), "values": {"Sp": 12345}})))
    expected = params.get_set("thesis_grid").to_array()
    expected[names.PARAM_INDEX["Sp"]] = 12345
    np.testing.assert_array_equal(c.start_theta(), expected)
    p.write_text("Sp: 1\n")
    with pytest.raises(ConfigError, match="missing parameters"):
        load_config(write(tmp_path, edit(start={"file": str(p)})))


def test_yaml_syntax_and_shape_errors(tmp_path):
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(write(tmp_path, "pairs: [\n"))
    with pytest.raises(ConfigError, match=r"\(top level\): expected a mapping"):
        load_config(write(tmp_path, "- 1\n"))
    with pytest.raises(ConfigError, match="missing key 'pairs'"):
        load_config(write(tmp_path, edit(pairs=KeyError)))
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")


def test_definition_hash():
    c = parse_config(BASE)
    h = c.definition_hash()
    assert with_overrides(c, output="elsewhere", max_passes=7).definition_hash() == h
    assert parse_config(edit(name="other", loop={"strategy": "pairwise", "max_passes": 9})).definition_hash() == h
    assert parse_config(edit(pairs__0__grid__Ds__upper=2250)).definition_hash() != h
    assert parse_config(edit(criterion="original")).definition_hash() != h
    assert parse_config(edit(simulation__duration=13.0)).definition_hash() != h


def test_finer_table_grids_keep_the_table_nodes(tmp_path):
    d = edit(pairs__1__grid={"table": 10})
    d["pairs"][0]["grid"]["Ds"] = {"table": 2}
    c = load_config(write(tmp_path, d, "ok.yaml"))
    sto, dsb = c.pairs[1].stiffness.values, c.pairs[1].damping.values
    assert len(sto) == 10 * (len(params.grid_values("Sto")) - 1) + 1
    assert set(params.grid_values("Sto")) <= set(sto) and np.diff(sto).max() == 1000
    assert set(params.grid_values("Dsb")) <= set(dsb) and np.diff(dsb).max() == 20
    assert c.pairs[0].damping.values == tuple(np.arange(0, 2001, 125.0))
    # multi-resolution axes divide each step, not the breakpoints
    swy = params.grid_values("Swy", 10)
    assert swy[:3].tolist() == [1000, 1100, 1200] and 10000 in swy and 11000 in swy
    assert 10100 not in swy and swy[-1] == 100000


def test_schedule(tmp_path):
    c = load_config(write(tmp_path, edit(loop={"strategy": "pairwise", "schedule": "concurrent"}),
                          "ok.yaml"))
    assert c.loop.schedule == "concurrent"
    base = parse_config(BASE)
    assert base.loop.schedule == "sequential"
    # the schedule changes the search path, so it changes the definition hash
    assert c.definition_hash() != base.definition_hash()
    assert with_overrides(base, schedule="concurrent").definition_hash() == c.definition_hash()
    clash = edit(loop={"strategy": "pairwise", "schedule": "concurrent"})
    clash["pairs"].append({"motion": "lateral", "params": ["Sp", "Ds"], "grid": "table"})
    with pytest.raises(ConfigError, match="loop.schedule: .*Sp is searched in both"):
        load_config(write(tmp_path, clash))


def test_thesis_fine_sweep():
    fine, coarse = (load_config(ROOT / "sweeps" / f) for f in ("thesis_fine.yaml", "thesis.yaml"))
    assert [g.label for g in fine.pairs] == TABLE_3_3 and fine.loop.schedule == "concurrent"
    assert fine.n_nodes == 101236 and coarse.n_nodes == 1309
    for f, c in zip(fine.pairs, coarse.pairs):
        assert set(c.stiffness.values) <= set(f.stiffness.values)
        assert set(c.damping.values) <= set(f.damping.values)


def test_strategy_default_settings_and_hash():
    """A new sweep fits by least squares unless it names the pair-wise search; the strategy's
    path-deciding settings are in the definition hash, its iteration limit is not, and a
    pair-wise sweep's hash is the one it had before strategies existed."""
    ls = parse_config(edit(loop={}))
    assert ls.strategy == "least_squares" and ls.least_squares.starts == 1
    pw = parse_config(BASE)
    assert pw.strategy == "pairwise" and pw.least_squares is None
    assert "strategy" not in pw.definition()
    assert ls.definition_hash() != pw.definition_hash()
    more = parse_config(edit(loop={"least_squares": {"iterations": 40}}))
    assert more.least_squares.iterations == 40
    assert more.definition_hash() == ls.definition_hash()
    starts = parse_config(edit(loop={"least_squares": {"starts": 3}}))
    assert starts.definition_hash() != ls.definition_hash()
    assert with_overrides(pw, strategy="least_squares").definition_hash() == ls.definition_hash()
    assert with_overrides(ls, strategy="pairwise").definition_hash() == pw.definition_hash()


@pytest.mark.parametrize("loop, match", [
    ({"strategy": "grid"}, r"loop.strategy: unknown value 'grid'"),
    ({"strategy": "pairwise", "least_squares": {"starts": 2}},
     r"loop.least_squares: settings of the least_squares strategy, but loop.strategy is pairwise"),
    ({"least_squares": {"starts": 0}}, r"loop.least_squares: least_squares: starts out of range"),
    ({"least_squares": {"start": 2}}, r"loop.least_squares.start: unknown key; did you mean 'starts'"),
    ({"least_squares": {"starts": 1.5}}, r"loop.least_squares.starts: expected an integer"),
    ({"least_squares": {"prefit_rest_rank": "linear"}},
     r"loop.least_squares.prefit_rest_rank: unknown value 'linear'"),
    ({"least_squares": {"prefit_rest_rank": 1}}, r"loop.least_squares.prefit_rest_rank"),
])
def test_strategy_errors_name_the_key(loop, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(edit(loop=loop))


def test_a_least_squares_key_added_later_keeps_old_hashes_at_its_off_value():
    """`surrogate_steps` came after least-squares sweeps were stored: at 0 (off) their
    definition hash, and so their resume, is what it was before the key existed; any other
    value (the default 4 included) is another sweep."""
    ls_def = {"strategy": "least_squares"}
    off = parse_config(edit(loop=ls_def | {"least_squares": {"surrogate_steps": 0}}))
    default = parse_config(edit(loop=ls_def))
    four = parse_config(edit(loop=ls_def | {"least_squares": {"surrogate_steps": 4}}))
    assert "surrogate_steps" not in off.definition()["strategy"]
    assert default.definition()["strategy"]["surrogate_steps"] == 4
    assert default.definition_hash() == four.definition_hash() != off.definition_hash()
    assert set(config_lib.LATER_OFF) <= set(vars(off.least_squares))

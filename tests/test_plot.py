"""Figures and the report, on a results folder written by the real sweep runner and store
with a fake evaluator (no simulation), plus a fake gains table."""

import re
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml
from matplotlib.image import imread

from mjx_shm import cli
from mjx_shm.model import names
from mjx_shm.plot import criterion_history, criterion_surface, gains_figure, make_report
from mjx_shm.search.loop import EvalResult
from mjx_shm.sweep.config import load_config
from mjx_shm.sweep.runner import run_sweep

IDX = names.PARAM_INDEX
DEF = {
    "name": "plot-test",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 0, "noise": 0.05}},
    "start": "thesis_initial",
    "simulation": {"duration": 12.0, "sample_rate": 50.0},
    "pairs": [
        {"motion": "vertical", "params": ["Sp", "Ds"],
         "grid": {"Sp": {"values": [60000, 80000, 100000]}, "Ds": {"values": [0, 750, 1500]}}},
        {"motion": "fore_aft", "params": ["Swy", "Dwy"],
         "grid": {"Swy": {"lower": 1000, "upper": 100000, "resolution": [1000, 10000]},
                  "Dwy": {"values": [0, 25, 50]}}},
        {"motion": "lateral", "params": ["Swx", "Dwx"],
         "grid": {"Swx": {"values": [500, 10000]}, "Dwx": {"values": [0, 10, 20]}}},
    ],
    "loop": {"strategy": "pairwise", "max_passes": 2, "rel_tol": None},
}
TARGET = {"Sp": 100000, "Ds": 750, "Swy": 20000, "Dwy": 25, "Swx": 500, "Dwx": 10}
MOTION_OF = {"Sp": "vertical", "Ds": "vertical", "Swy": "fore_aft", "Dwy": "fore_aft",
             "Swx": "lateral", "Dwx": "lateral"}


class Fake:
    """Quadratic in log1p(parameter) per motion; diverges for Swy < 3000 with Dwy = 50."""

    def evaluate(self, motion, thetas):
        crit = np.array([1 + sum((np.log1p(t[IDX[n]]) - np.log1p(v)) ** 2
                                 for n, v in TARGET.items() if MOTION_OF[n] == motion)
                         for t in thetas])
        div = np.array([motion == "fore_aft" and t[IDX["Swy"]] < 3000 and t[IDX["Dwy"]] == 50
                        for t in thetas])
        return EvalResult(np.where(div, np.inf, crit), div)

    def fingerprint(self):
        return "fake-plot"


def fake_gains(passes, freqs=np.geomspace(0.3, 8.0, 25)):
    """Resonance-like gains and coherence for every motion, segment and dof."""
    rows = []
    for m in names.MOTIONS:
        for s_i, seg in enumerate(names.RESPONSE_SEGMENTS):
            for d_i, dof in enumerate(names.DOFS):
                for src, node, fn in [("reference_synthetic", np.nan, 4.0)] + [
                        ("model", p, 3.0 + 0.4 * p) for p in passes]:
                    r = freqs / (fn + 0.3 * s_i)
                    gain = (1 + 0.2 * d_i) / np.sqrt((1 - r ** 2) ** 2 + (0.6 * r) ** 2)
                    rows.append(pd.DataFrame({
                        "motion": m, "segment": seg, "dof": dof, "freq_hz": freqs, "gain": gain,
                        "phase_deg": -90 * r, "coherence": np.clip(1 - 0.05 * r ** 2, 0, 1),
                        "node": node, "source": src}))
    return pd.concat(rows, ignore_index=True)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("plot")
    definition = root / "plot-test.yaml"
    definition.write_text(yaml.safe_dump(DEF))
    out = root / "results" / "plot-test"
    run_sweep(load_config(definition), Fake(), out, progress=False)
    fake_gains(range(3)).to_parquet(out / "gains.parquet", index=False)
    report = make_report(out)
    return out, report


def pngs(out):
    return sorted(p.name for p in (out / "plots").glob("*.png"))


def test_report_writes_readable_pngs(results):
    out, report = results
    assert report == out / "report.md" and report.exists()
    files = pngs(out)
    expected = {"criterion_history.png", "gains_fore_aft.png", "gains_lateral.png",
                "gains_vertical.png"} | {f"surface_p{p}_s{s}_{pair}.png" for p in (1, 2)
                                         for s, pair in enumerate(("Sp_Ds", "Swy_Dwy", "Swx_Dwx"))}
    assert set(files) == expected
    for name in files:
        img = imread(out / "plots" / name)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05, f"{name} looks blank"


def test_report_links_and_summary(results):
    out, report = results
    text = report.read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(links) == sorted(f"plots/{n}" for n in pngs(out))
    assert all((out / link).exists() for link in links)
    assert "**SYNTHETIC" in text and "thesis_grid" in text
    assert "# Sweep report: plot-test" in text
    assert re.search(r"\| Sp \| N/m \| 80000 \| 100000 \| yes \|", text)   # start -> final
    assert re.search(r"\| Dwy \| N m s/rad \|", text)
    assert "Sp=100000 at the grid's upper bound" in text                   # boundary warning
    assert "Diverged: 4 rows" in text                                      # 2 per pass
    assert re.search(r"\| 0 \| [\d.]+ \| [\d.]+ \| [\d.]+ \| [\d.]+ \|", text)


def test_gains_figure_layout_and_synthetic_label(results):
    gains = fake_gains([0, 1, 2])
    fig = gains_figure(gains, "lateral")
    assert len(fig.axes) == 6 * 3                       # y, roll, yaw
    assert "SYNTHETIC reference" in fig._suptitle.get_text()
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("SYNTHETIC reference" in t for t in legend)
    assert legend[1:] == ["model, start set (pass 0)", "model, pass 2"]
    axes = np.array(fig.axes).reshape(6, 3)             # rows: 3 gains, 3 coherences
    assert axes[0, 0].get_xscale() == "log" and axes[0, 0].get_xlim() == pytest.approx((0.3, 8))
    assert [a.get_ylabel() for a in axes[:, 0]] == [
        "head gain (m/m)", "trunk gain (m/m)", "pelvis gain (m/m)",
        "head coherence (-)", "trunk coherence (-)", "pelvis coherence (-)"]
    assert axes[0, 1].get_ylabel() == "head gain (rad/m)"          # roll column
    assert [a.get_title() for a in axes[0]] == ["y displacement", "roll motion", "yaw motion"]
    fig = gains_figure(gains.replace({"source": {"reference_synthetic": "reference"}}),
                       "vertical", passes=[1], all_dofs=True)
    assert len(fig.axes) == 36 and "SYNTHETIC" not in fig._suptitle.get_text()
    with pytest.raises(ValueError, match="pass"):
        gains_figure(gains, "vertical", passes=[7])
    # a pass whose run diverged (its gains NaN, flagged) says so in the legend (issue 32)
    model = gains.source == "model"
    marked = gains.assign(diverged=model & (gains.node == 2))
    marked.loc[marked.diverged, "gain"] = np.nan
    legend = [t.get_text() for t in gains_figure(marked, "lateral").legends[0].get_texts()]
    assert legend[1:] == ["model, start set (pass 0)", "model, pass 2: DIVERGED, no gains"]


def test_surface_and_history_figures(results):
    out, _ = results
    nodes = pd.read_parquet(out / "nodes.parquet")
    fig = criterion_surface(nodes, 1, 1)                 # Swy/Dwy: log stiffness axis, diverged
    heat = fig.axes[0]
    assert heat.get_yscale() == "log" and heat.get_xscale() == "linear"
    labels = [t.get_text() for t in heat.get_legend().get_texts()]
    assert "diverged (2)" in labels and "chosen" in labels
    with pytest.raises(ValueError, match="pass 9"):
        criterion_surface(nodes, 9, 0)
    hist = criterion_history(pd.read_parquet(out / "passes.parquet"))
    lines = [t.get_text() for t in hist.axes[0].get_legend().get_texts()]
    assert set(lines) == {"vertical", "fore-aft", "lateral", "total"}


def test_report_without_gains(results, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(results[0], out)
    (out / "gains.parquet").unlink()
    text = make_report(out, surfaces="last").read_text()
    assert "gains.parquet not found" in text and "**SYNTHETIC" in text   # from sweep.yaml
    assert not list((out / "plots").glob("gains_*.png"))
    assert not list((out / "plots").glob("surface_p1_*.png"))         # stale ones removed
    assert len(list((out / "plots").glob("surface_p2_*.png"))) == 3


def test_cli(results, tmp_path, capsys):
    out = tmp_path / "cli"
    shutil.copytree(results[0], out)
    (out / "gains.parquet").unlink()                     # keep it quick: no gains figures
    assert cli.main(["plot", str(out), "--surfaces", "none"]) == 0
    assert capsys.readouterr().out.strip() == (f"wrote {out / 'report.md'} and 1 figure in "
                                               f"{out / 'plots'} (criterion history)")
    empty = tmp_path / "empty-results"
    empty.mkdir()
    assert cli.main(["plot", str(empty)]) == 2
    err = capsys.readouterr().err
    assert "empty-results" in err and "nodes.parquet" in err
    with pytest.raises(FileNotFoundError, match="empty-results"):
        make_report(empty)

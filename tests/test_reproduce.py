"""`mjx-shm reproduce` (mjx_shm/plot/reproduce.py, its parts in mjx_shm/plot/reproduction/):
the finding judges on hand-made gain arrays (no simulation), the spectra on a known linear
system, and one quick end-to-end run (two variants, 12 s records, vertical motion) that
writes the document and its figures."""

from __future__ import annotations

import re

import numpy as np
import pytest

from mjx_shm.model import names
from mjx_shm.plot import reproduce as rp
from mjx_shm.plot.reproduction import findings, judges, spectra, variants

FREQS = np.round(np.arange(1, 501) * 0.1, 10)          # 0.1 .. 50 Hz, as 10 s segments give


def resonance(f0: float, peak: float, f=FREQS) -> np.ndarray:
    """A transmissibility-like curve: 1 at low frequency, `peak` at f0."""
    zeta = 1.0 / (2.0 * peak)
    r = f / f0
    return np.sqrt((1 + (2 * zeta * r) ** 2) / ((1 - r ** 2) ** 2 + (2 * zeta * r) ** 2))


def spectrum(scale: float = 1.0, coherence: float = 0.95, f0: float = 5.0,
             peak: float = 1.5, out_of_plane: float = 0.0) -> spectra.Spectrum:
    gain = np.zeros((3, 6, FREQS.size))
    for i in range(3):
        for j in range(6):
            gain[i, j] = scale * resonance(f0, peak)
    for j in (1, 3, 5):                                   # y, roll, yaw
        gain[:, j] *= out_of_plane if out_of_plane else 1.0
    coh = np.full((3, 6, FREQS.size), coherence)
    return spectra.Spectrum(freqs=FREQS, gain=gain, coherence=coh)


def all_motions(**kw) -> dict:
    return {mo: spectrum(**kw) for mo in names.MOTIONS}


# --- judges on hand-made arrays ------------------------------------------------------------

def test_highest_gain_is_judged_highest():
    results = {"a": all_motions(scale=1.2), "b": all_motions(), "c": all_motions(scale=0.9)}
    ch = [("lateral", s, "y") for s in names.RESPONSE_SEGMENTS]
    v = judges.judge_extreme(results, "a", ("a", "b", "c"), ch)
    assert v.verdict == judges.REPRODUCED and "3 of 3" in v.measured
    v = judges.judge_extreme(results, "b", ("a", "b", "c"), ch)
    assert v.verdict == judges.NOT_REPRODUCED and "0 of 3" in v.measured
    assert judges.judge_extreme(results, "c", ("a", "b", "c"), ch,
                                highest=False).verdict == judges.REPRODUCED


def test_highest_in_one_channel_only_is_not_reproduced_unless_any():
    a = all_motions()
    a["lateral"].gain[0, 1] *= 1.5                          # head y only
    results = {"a": a, "b": all_motions()}
    ch = [("lateral", s, "y") for s in names.RESPONSE_SEGMENTS]
    v = judges.judge_extreme(results, "a", ("a", "b"), ch)
    assert v.verdict == judges.NOT_REPRODUCED and "1 of 3" in v.measured
    assert (judges.judge_extreme(results, "a", ("a", "b"), ch, need="any").verdict
            == judges.REPRODUCED)


def test_coherence_ties_and_peaks():
    results = {"a": all_motions(coherence=0.951), "b": all_motions(coherence=0.95)}
    ch = [("fore_aft", s, "x") for s in names.RESPONSE_SEGMENTS]
    v = judges.judge_extreme(results, "a", ("a", "b"), ch, what="coherence")
    assert v.verdict == judges.NOT_REPRODUCED and "3 ties" in v.measured
    results = {"a": all_motions(coherence=0.99), "b": all_motions(coherence=0.9)}
    assert judges.judge_extreme(results, "a", ("a", "b"), ch,
                                what="coherence").verdict == judges.REPRODUCED
    results = {"a": all_motions(peak=2.0), "b": all_motions(peak=1.5)}
    assert judges.judge_extreme(results, "a", ("a", "b"), [("vertical", "head", "z")],
                                metric="peak").verdict == judges.REPRODUCED


def test_missing_or_diverged_variant_is_not_checkable():
    results = {"a": all_motions()}
    v = judges.judge_extreme(results, "a", ("a", "b"), [("vertical", "head", "z")])
    assert v.verdict == judges.NOT_CHECKABLE and "b (vertical)" in v.why
    bad = spectra.Spectrum(FREQS, np.full((3, 6, FREQS.size), np.nan),
                           np.full((3, 6, FREQS.size), np.nan), diverged=True)
    results = {"a": all_motions(), "b": {"vertical": bad}}
    assert judges.judge_extreme(results, "a", ("a", "b"),
                                [("vertical", "head", "z")]).verdict == judges.NOT_CHECKABLE


def test_channels_at_rest_are_left_out():
    results = {"a": all_motions(out_of_plane=1e-12), "b": all_motions(out_of_plane=1e-12)}
    v = judges.judge_extreme(results, "a", ("a", "b"), [("vertical", "head", "yaw")],
                             what="coherence")
    assert v.verdict == judges.NOT_CHECKABLE and "no moving channel" in v.measured


def test_agreement_and_difference():
    results = {"a": all_motions(), "b": all_motions(scale=1.01), "c": all_motions(scale=1.3)}
    assert judges.judge_agree(results, "b", "a", ["lateral"], judges.SAME,
                              expect_same=True).verdict == judges.REPRODUCED
    assert judges.judge_agree(results, "c", "a", ["lateral"], judges.LARGE,
                              expect_same=False).verdict == judges.REPRODUCED
    assert judges.judge_agree(results, "b", "a", ["lateral"], judges.LARGE,
                              expect_same=False).verdict == judges.NOT_REPRODUCED
    assert judges.normalised_difference(results["c"]["lateral"], results["a"]["lateral"],
                                        "head", "y") == pytest.approx(0.3, rel=1e-9)


def test_published_range_and_low_frequency():
    ok = {"default": all_motions(f0=5.0, peak=1.5)}
    assert judges.judge_head_z_range(ok, ["default"]).verdict == judges.REPRODUCED
    assert judges.judge_low_frequency(ok).verdict == judges.REPRODUCED
    high = {"default": all_motions(f0=5.0, peak=8.0)}
    assert judges.judge_head_z_range(high, ["default"]).verdict == judges.NOT_REPRODUCED
    late = {"default": all_motions(f0=8.0, peak=1.5)}
    assert judges.judge_head_z_range(late, ["default"]).verdict == judges.NOT_REPRODUCED
    assert judges.judge_low_frequency({"default": all_motions(scale=1.3)}).verdict == \
        judges.NOT_REPRODUCED
    p = findings.plausibility(high)
    assert dict(p["checks"])["vertical: every z peak <= 3.0"] is False
    assert dict(findings.plausibility(ok)["checks"])["vertical: every z peak <= 3.0"] is True


def test_asymmetry_and_time_step():
    sym = {"default": all_motions(out_of_plane=1e-14)}
    assert judges.judge_asymmetry(sym).verdict == judges.NOT_REPRODUCED
    assert judges.judge_asymmetry({"default": all_motions(out_of_plane=0.2)}).verdict == \
        judges.REPRODUCED
    conv = {"default": all_motions(scale=1.005), "dt_0.5ms": all_motions(scale=1.002),
            "dt_0.2ms": all_motions()}
    assert judges.judge_timestep_accuracy(conv).verdict == judges.REPRODUCED
    moved = {"default": all_motions(scale=1.2), "dt_0.5ms": all_motions(scale=1.1),
             "dt_0.2ms": all_motions()}
    assert judges.judge_timestep_accuracy(moved).verdict == judges.NOT_REPRODUCED


def test_every_finding_gives_a_verdict():
    results = {v.name: all_motions(scale=1 + 0.01 * i) for i, v in enumerate(variants.VARIANTS)}
    rows = findings.evaluate_findings(results)
    assert len(rows) == len(findings.FINDINGS)
    assert {r["verdict"] for r in rows} <= set(judges.VERDICTS)
    assert len({r["key"] for r in rows}) == len(rows)
    # No simulation at all: nothing to compare, nothing claimed.
    empty = findings.evaluate_findings({})
    assert all(r["verdict"] == judges.NOT_CHECKABLE for r in empty)


def test_spectrum_of_a_known_linear_system():
    fs, n = 100.0, 4000
    rng = np.random.default_rng(0)
    u = rng.standard_normal(n)
    seg = np.zeros((n, 3, 6))
    seg[:, 0, 2] = 2.0 * u                                # head z = 2 u
    seg[1:, 1, 0] = 0.5 * u[:-1]                          # trunk x = 0.5 u delayed a sample
    s = spectra.spectrum_from_records(u, seg, fs, segment_s=10.0)
    assert s.freqs[0] == pytest.approx(0.1)
    np.testing.assert_allclose(s.channel("head", "z"), 2.0, rtol=1e-9)
    np.testing.assert_allclose(s.channel("head", "z", "coherence"), 1.0, rtol=1e-9)
    assert s.mean("trunk", "x", (0.3, 8.0)) == pytest.approx(0.5, rel=0.02)
    assert not s.moves("pelvis", "yaw")
    assert np.all(s.channel("pelvis", "yaw", "coherence") == 0.0)


# --- quick end-to-end run ------------------------------------------------------------------

def test_quick_reproduce_writes_the_document(tmp_path):
    out = tmp_path / "REPRODUCTION.md"
    path = rp.reproduce(out=out, duration=12.0, variants=("default", "no_friction"),
                        motions=("vertical",), workers=2, log=None)
    text = path.read_text()
    assert "## Plausible transmissibility at the thesis's values" in text
    assert "Mirakhorlo" in text and "not available here" in text
    rows = [line for line in text.splitlines() if re.match(r"\| \d+ \| ", line)]
    assert len(rows) == len(findings.FINDINGS)
    for line in rows:
        assert any(f"**{v}**" in line for v in judges.VERDICTS), line
    # Findings this run can decide are decided; those needing other variants are not.
    by_claim = {r.split(" | ")[2]: r for r in rows}
    assert "**not checkable here**" in by_claim[
        "fore-aft: the two-block backrest has the highest x coherence"]
    z = by_claim["z gains in vertical motion match the experiment well above 2 Hz"]
    assert "**reproduced**" in z or "**not reproduced**" in z
    assert re.search(r"\| vertical, z \| [\d.]+ / [\d.]+ / [\d.]+ \|", text)
    assert "| thesis_grid |" in text and "| thesis_initial |" in text   # backrest load
    pngs = sorted((tmp_path / "img" / "reproduction").glob("*.png"))
    assert [p.name for p in pngs] == ["factors_vertical.png"]
    assert "img/reproduction/factors_vertical.png" in text
    assert pngs[0].stat().st_size < 200_000


def test_coherence_range_and_cli_registration():
    results = {"a": all_motions(coherence=0.9), "b": all_motions(coherence=0.99)}
    (lo, lo_where), (hi, hi_where) = findings.coherence_range(results)
    assert lo == pytest.approx(0.9) and lo_where.startswith("a, ")
    assert hi == pytest.approx(0.99) and hi_where.startswith("b, ")
    assert findings.coherence_range({}) is None
    from mjx_shm.cli import build_parser

    args = build_parser().parse_args(["reproduce", "--quick", "--out", "x.md"])
    assert args.quick and args.out == "x.md" and args.duration is None and callable(args.func)

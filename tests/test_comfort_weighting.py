"""ISO 2631-1 frequency weightings and metrics against the standard's tables and analytic answers.

Reference values: ISO 2631-1:1997, Table 3 (principal weightings Wk, Wd, Wf) and Table 4
(additional weightings Wc, We, Wj), column "factor x 1000", at the nominal one-third-octave
centre frequencies. The tables are computed at the *nominal* frequencies (0.125, 0.16,
0.315, ... Hz), not at the exact 10^(x/10) Hz: at the exact ones Wk(0.125) would read 49.3, not
the printed 48.6.

Source of the values (checked 2026-12-15; no copy of the standard itself was at hand): the
table typed from ISO 2631-1 Tables 3 and 4 in an open-source Python ISO 2631 analyser on
GitHub (class `ISO2631Analyzer`, dict `frequency_weightings`, "Exact frequency weightings from
ISO 2631-1 Tables 3 and 4"; the code-search index that found it does not name its repository),
0.1-80 Hz for Wk, Wd, Wc, We, Wj and 0.02-4 Hz for Wf. Every value below agrees with it except
two where that table has an evident typing slip, both far off the smooth curve and off the
Annex A formulae by 10 and 100 units of the last digit: Wd at 10 Hz (it prints 212; the neighbours 253 and
161 and the formula give 202, kept here) and Wj at 4 Hz (it prints 528 between 524 and 793;
the formula gives 628; the point is left out here). Wk from 100 to 400 Hz is not in that
table and stays as first typed. The weighting parameters (Table A.2, docs/comfort.md) agree
with Table 3.1 of the Larson Davis HVM200 reference manual (sourced from ISO 8041), p. 3-16.

Tolerances: the printed factors have three significant digits (two below 1). The analog
weighting equals 179 of the 181 printed values within half a unit of the last printed digit;
two sit just beyond it as if truncated, not rounded (Wk at 1.25 Hz is 484.55, printed 484; at
16 Hz 768.70, printed 768). The test therefore allows one unit of the last printed digit
(`ROUND_UNITS`; at most 1 % or 0.09 dB for three digits), and checks the issue's acceptance
bound, 0.1 dB (`TABLE_DB_TOL`), as well. The largest deviation in dB is 0.079 dB (Wf at
3.15 Hz, computed 0.2523, printed 0.25 with two digits).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal as sps

from mjx_shm.comfort import metrics
from mjx_shm.comfort.weighting import WEIGHTINGS, get_weighting

TABLE_DB_TOL = 0.1          # dB, the bound against the standard's table
ROUND_UNITS = 1.0           # units of the last printed digit (see the docstring)
FILTER_DB_TOL_1K = 0.15     # dB, digital vs analog at fs = 1 kHz, 0.1-80 Hz (0.02-4 Hz for Wf)
FILTER_DB_TOL_100 = 0.30    # dB, digital vs analog at fs = 100 Hz, f <= fs/10
BILINEAR_TOL = 1e-10        # relative, our bilinear vs scipy.signal.bilinear
EXACT_TOL = 1e-9            # relative, FFT-weighted whole-period sines vs the analytic answer
FILTER_SINE_TOL = 1e-4      # relative, time-domain filter, steady 4 Hz sine at 1 kHz
SHOCK_FFT_TOL = 1e-5        # relative, VDV of a weighted impulse, FFT route vs analog impulse response
SHOCK_FILTER_TOL = 1e-3     # relative, the same through the bilinear filter at 2 kHz

NOMINAL = ("0.02 0.025 0.0315 0.04 0.05 0.063 0.08 0.1 0.125 0.16 0.2 0.25 0.315 0.4 0.5 "
           "0.63 0.8 1 1.25 1.6 2 2.5 3.15 4 5 6.3 8 10 12.5 16 20 25 31.5 40 50 63 80 100 "
           "125 160 200 250 315 400").split()

# ISO 2631-1:1997 Table 3 / Table 4, factor x 1000, from the first listed frequency on.
TABLE = {
    "Wk": ("0.1", "31.2 48.6 79.0 121 182 263 352 418 459 477 482 484 494 531 631 804 967 "
                  "1039 1054 1036 988 902 768 636 513 405 314 246 186 132 88.7 54.0 28.5 "
                  "15.2 7.90 3.98 1.95"),
    "Wd": ("0.1", "62.4 97.3 158 243 365 530 713 853 944 992 1011 1008 968 890 776 642 512 "
                  "409 323 253 202 161 125 100 80.0 63.2 49.4 38.8 29.5 21.1 14.1"),
    "Wf": ("0.02", "24.2 37.7 59.7 97.1 157 267 461 695 895 1006 992 854 619 384 224 116 "
                   "53.0 23.5 9.98 3.77 1.55 0.64 0.25 0.097"),
    "We": ("0.1", "62.5 97.5 159 245 368 536 723 862 939 941 880 772 632 512 409 323 253 "
                  "202 160 125 100 80.1 62.5 50.0 39.9 31.6 24.7 19.4 14.8 10.5"),
    "Wc": ("0.1", "62.4 97.2 158 243 364 527 708 843 929 972 991 1000 1007 1012 1017 1022 "
                  "1024 1013 974 891 776 647 512 409 325 256 199 156 118 84.4"),
    "Wj": ("0.1", "31.0 48.3 78.5 120 181 262 351 417 458 478 484 485 483 482 489 524 - 793 "
                  "946 1017 1030 1026 1018 1012 1007 1001 991 972 931 843"),
}


def _table_rows():
    for name, (start, values) in TABLE.items():
        freqs = NOMINAL[NOMINAL.index(start):]
        for f, v in zip(freqs, values.split()):
            if v != "-":          # a value the source misprints (see the docstring)
                yield name, float(f), v


@pytest.mark.parametrize("name,freq,printed", list(_table_rows()))
def test_weighting_matches_standard_table(name, freq, printed):
    value = float(printed)
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    computed = 1000.0 * float(get_weighting(name).magnitude(freq))
    assert abs(computed - value) <= ROUND_UNITS * 10.0 ** -decimals, (computed, printed)
    assert abs(20 * math.log10(computed / value)) <= TABLE_DB_TOL


def test_table_has_every_row():
    assert {n: len(v.split()) for n, (_, v) in TABLE.items()} == {
        "Wk": 37, "Wd": 31, "Wf": 24, "We": 30, "Wc": 30, "Wj": 30}


def _scipy_sos(w, fs):
    """Each analog section frequency-scaled for pre-warping, then scipy.signal.bilinear."""
    rows = []
    for b, a, f_m in w.sections_s():
        w_m = 2 * math.pi * min(f_m, fs / 4)
        k = (w_m / math.tan(w_m / (2 * fs))) / (2 * fs)   # H(s k) through bilinear(., fs)
        scale = np.array([k * k, k, 1.0])
        bz, az = sps.bilinear(b * scale, a * scale, fs=fs)
        bz, az = np.pad(bz, (3 - len(bz), 0)), np.pad(az, (3 - len(az), 0))
        rows.append(np.concatenate([bz, az]) / az[0])
    return np.array(rows)


@pytest.mark.parametrize("name", sorted(WEIGHTINGS))
@pytest.mark.parametrize("fs", [100.0, 1000.0])
def test_sos_equals_scipy_bilinear(name, fs):
    ours, ref = WEIGHTINGS[name].sos(fs), _scipy_sos(WEIGHTINGS[name], fs)
    np.testing.assert_allclose(ours, ref, rtol=BILINEAR_TOL, atol=BILINEAR_TOL)


@pytest.mark.parametrize("name", sorted(WEIGHTINGS))
def test_digital_filter_follows_analog(name):
    w = WEIGHTINGS[name]
    for fs, f_hi, tol in ((1000.0, 80.0, FILTER_DB_TOL_1K), (100.0, 10.0, FILTER_DB_TOL_100)):
        f = np.geomspace(0.02, 4.0, 200) if name == "Wf" else np.geomspace(0.1, f_hi, 300)
        _, h_d = sps.sosfreqz(w.sos(fs), worN=f, fs=fs)
        err = 20 * np.log10(np.abs(h_d) / w.magnitude(f))
        assert np.max(np.abs(err)) <= tol, (fs, f[np.argmax(np.abs(err))], np.max(np.abs(err)))


def test_upward_step_is_unity_at_high_frequency():
    # Wk's step rises from (w5/w6)^2 to 1; Wk(6.3 Hz) is 1.054 in Table 3
    b, a, _ = WEIGHTINGS["Wk"].sections_s()[-1]
    assert b[0] / a[0] == pytest.approx(1.0, rel=1e-12)
    assert b[2] / a[2] == pytest.approx((2.37 / 3.35) ** 2, rel=1e-12)


# ---- known-answer signals --------------------------------------------------------------------

def _sine(freq, amp, duration, fs):
    t = np.arange(int(round(duration * fs))) / fs
    return amp * np.sin(2 * math.pi * freq * t)


def test_sine_4hz_fft_route_exact():
    amp, fs, duration = 0.7, 1000.0, 20.0
    a = _sine(4.0, amp, duration, fs)
    gain = float(get_weighting("Wk").magnitude(4.0))
    a_w = metrics.weighted(a, fs, "Wk", method="fft")
    rms_ref = amp * gain / math.sqrt(2)
    assert float(metrics.rms(a_w)) == pytest.approx(rms_ref, rel=EXACT_TOL)
    # the weighted sine's peak falls between samples: at most 1 - cos(pi f/fs) below sqrt(2)
    peak_slack = 1 - math.cos(math.pi * 4.0 / fs)
    assert math.sqrt(2) * (1 - peak_slack) - 1e-12 <= float(metrics.crest_factor(a_w)) <= math.sqrt(2) + 1e-12
    vdv_ref = (3 / 8) ** 0.25 * amp * gain * duration ** 0.25   # int sin^4 = 3T/8
    assert float(metrics.vdv(a_w, fs)) == pytest.approx(vdv_ref, rel=EXACT_TOL)
    run = metrics.running_rms(a_w, fs, tau=1.0)
    np.testing.assert_allclose(run[1000:], rms_ref, rtol=EXACT_TOL)   # whole periods per window
    assert float(metrics.mtvv(a_w, fs)) == pytest.approx(rms_ref, rel=1e-6)
    m = metrics.axis_metrics(a, fs, "Wk")
    assert m["mtvv_ratio"] == pytest.approx(1.0, rel=1e-6)
    assert m["vdv_ratio"] == pytest.approx((3 / 8) ** 0.25 * math.sqrt(2), rel=1e-9)


def test_sine_4hz_filter_route_steady_state():
    amp, fs = 0.7, 1000.0
    a = _sine(4.0, amp, 40.0, fs)
    a_w = metrics.weighted(a, fs, "Wk", method="filter")[20000:]   # 20 s for the transient
    rms_ref = amp * float(get_weighting("Wk").magnitude(4.0)) / math.sqrt(2)
    assert float(metrics.rms(a_w)) == pytest.approx(rms_ref, rel=FILTER_SINE_TOL)
    assert float(metrics.crest_factor(a_w)) == pytest.approx(math.sqrt(2), rel=FILTER_SINE_TOL)


def test_msdv_of_a_sine_wf():
    amp, fs, duration = 0.5, 20.0, 100.0        # 0.16 Hz: 16 whole periods
    a_w = metrics.weighted(_sine(0.16, amp, duration, fs), fs, "Wf")
    ref = amp * float(get_weighting("Wf").magnitude(0.16)) / math.sqrt(2) * math.sqrt(duration)
    assert float(metrics.msdv(a_w, fs)) == pytest.approx(ref, rel=EXACT_TOL)


def test_unweighted_rectangular_shock():
    fs, h, d, total = 1000.0, 3.0, 0.2, 10.0
    a = np.zeros(int(total * fs))
    a[2000:2000 + int(d * fs)] = h
    assert float(metrics.vdv(a, fs)) == pytest.approx(h * d ** 0.25, rel=1e-12)
    assert float(metrics.rms(a)) == pytest.approx(h * math.sqrt(d / total), rel=1e-12)
    assert float(metrics.crest_factor(a)) == pytest.approx(math.sqrt(total / d), rel=1e-12)
    assert float(metrics.mtvv(a, fs, tau=1.0)) == pytest.approx(h * math.sqrt(d / 1.0), rel=1e-12)


def _analog_impulse_vdv(name):
    """VDV of the analog weighting's unit impulse response, from scipy.signal.impulse."""
    num, den = np.array([1.0]), np.array([1.0])
    for b, a, _ in get_weighting(name).sections_s():
        num, den = np.polymul(num, b), np.polymul(den, a)
    t = np.linspace(0.0, 20.0, 2_000_001)
    _, h = sps.impulse((np.trim_zeros(num, "f"), den), T=t)
    return float((np.sum(h ** 4) * (t[1] - t[0])) ** 0.25)


def test_vdv_of_a_weighted_shock():
    # A velocity step of J m/s is an acceleration impulse J delta(t): its weighted VDV is
    # J (int h^4 dt)^(1/4) with h the weighting's impulse response.
    jump, fs = 0.1, 2000.0
    a = np.zeros(int(20 * fs))
    a[int(2 * fs)] = jump * fs                         # area jump (m/s)
    ref = jump * _analog_impulse_vdv("Wk")
    fft = float(metrics.vdv(metrics.weighted(a, fs, "Wk", method="fft"), fs))
    filt = float(metrics.vdv(metrics.weighted(a, fs, "Wk", method="filter"), fs))
    assert fft == pytest.approx(ref, rel=SHOCK_FFT_TOL)
    assert filt == pytest.approx(ref, rel=SHOCK_FILTER_TOL)


def test_exponential_running_rms_of_a_step():
    # a^2 = 1 from t = 0: y(t) = 1 - exp(-t/tau) exactly for the recursion at the samples
    fs, tau = 100.0, 1.0
    run = metrics.running_rms(np.ones(500), fs, tau, form="exponential")
    n = np.arange(1, 501)
    ref = np.sqrt((1 - math.exp(-1 / (fs * tau)) ** n) / (fs * tau) / (1 - math.exp(-1 / (fs * tau))))
    np.testing.assert_allclose(run, ref, rtol=1e-12)


# ---- totals and comfort bands -----------------------------------------------------------------

def test_vibration_total_value_with_comfort_and_health_factors():
    aw = {"x": 0.3, "y": 0.2, "z": 0.5}
    comfort = {ax: k for ax, (_, k) in metrics.COMFORT_FACTORS["seat"].items()}
    health = {ax: k for ax, (_, k) in metrics.HEALTH_FACTORS.items()}
    assert metrics.vibration_total_value(aw, comfort) == pytest.approx(math.sqrt(0.38))
    assert metrics.vibration_total_value(aw, health) == pytest.approx(
        math.sqrt(1.96 * 0.09 + 1.96 * 0.04 + 0.25))
    with pytest.raises(ValueError, match="k-factor"):
        metrics.vibration_total_value({"q": 1.0}, comfort)


@pytest.mark.parametrize("a_v,bands", [
    (0.1, ["not uncomfortable"]),
    (0.315, ["a little uncomfortable"]),
    (0.55, ["a little uncomfortable", "fairly uncomfortable"]),
    (0.7, ["fairly uncomfortable"]),
    (0.9, ["fairly uncomfortable", "uncomfortable"]),
    (1.3, ["uncomfortable", "very uncomfortable"]),
    (2.2, ["very uncomfortable", "extremely uncomfortable"]),
    (3.0, ["extremely uncomfortable"]),
])
def test_comfort_bands_annex_c(a_v, bands):
    assert metrics.comfort_bands(a_v) == bands

"""Welch H1 spectra against SciPy and a base-excited oscillator; gains table; `mjx-shm gains` CLI."""

import jax
import numpy as np
import pandas as pd
import pytest
import scipy.signal as ss

from mjx_shm import cli
from mjx_shm.response import spectra, table

_SCIPY_RTOL = 1e-6


def _transmissibility(f, fn, zeta):
    """Base-excited mass-spring-damper: x'' = -2 zeta w (x - u)' - w^2 (x - u)."""
    w, big_w = 2 * np.pi * fn, 2 * np.pi * f
    return (w**2 + 2j * zeta * w * big_w) / (w**2 - big_w**2 + 2j * zeta * w * big_w)


def _filter(u, fs, h_of_f):
    """Exact (periodic steady-state) response of a linear system, by frequency-domain filtering."""
    f = np.fft.rfftfreq(u.size, 1 / fs)
    return np.fft.irfft(h_of_f(f) * np.fft.rfft(u), n=u.size)


@pytest.mark.parametrize("detrend,noverlap", [("constant", None), ("linear", 30), ("none", 0)])
def test_matches_scipy(detrend, noverlap):
    rng = np.random.default_rng(0)
    fs, t = 20.0, 1000
    u = rng.standard_normal(t)
    y = 0.5 * np.roll(u[None, None, :], 3, axis=-1) + rng.standard_normal((2, 3, t))  # (2, 3, T)
    cfg = spectra.WelchConfig(fs=fs, nperseg=128, noverlap=noverlap, detrend=detrend)
    freqs, h, coh = spectra.frequency_response(u, y, cfg)
    gain, phase = spectra.gain_phase(h)

    kw = dict(fs=fs, window="hann", nperseg=128, noverlap=noverlap,
              detrend=False if detrend == "none" else detrend)
    f_ref, p_uy = ss.csd(u[None, None, :], y, **kw)
    _, p_uu = ss.welch(u, **kw)
    _, c_ref = ss.coherence(u[None, None, :], y, **kw)
    h_ref = (p_uy / p_uu[None, None, :])[..., 1:]                 # scipy: conj(U) Y / |U|^2
    np.testing.assert_allclose(freqs, f_ref[1:], rtol=1e-12)
    np.testing.assert_allclose(gain, np.abs(h_ref), rtol=_SCIPY_RTOL)
    np.testing.assert_allclose(np.asarray(h), h_ref, rtol=_SCIPY_RTOL)
    np.testing.assert_allclose(phase, np.degrees(np.angle(h_ref)), rtol=_SCIPY_RTOL, atol=1e-9)
    np.testing.assert_allclose(coh, c_ref[..., 1:], rtol=_SCIPY_RTOL)


def test_phase_sign_is_output_relative_to_input():
    fs, t = 100.0, 4000
    u = np.random.default_rng(1).standard_normal(t)
    y = np.roll(u, 5)                                               # y lags u by 0.05 s
    cfg = spectra.WelchConfig.default(fs, segment_s=5.0)
    freqs, h, _ = spectra.frequency_response(u, y[None, :], cfg)
    _, phase = spectra.gain_phase(h)
    f = np.asarray(freqs)
    m = (f > 0.5) & (f < 5.0)                                       # |phase| < 90 deg, no wrap
    # scatter ~1 deg: samples shifted across segment edges act as a little uncorrelated noise
    np.testing.assert_allclose(np.asarray(phase)[0, m], -360 * f[m] * 0.05, atol=2.0)


# Oscillator test. Record 400 s at 50 Hz, default 10 s / 50% segments: n_d = 79 averages.
# Errors of H1 on noise-free data come from (i) the Hann kernel smoothing |H|^2 over about
# +-0.15 Hz: relative bias ~ (0.15 / half-power bandwidth 2.4 Hz)^2 ~ 0.4%; (ii) output that a
# segment owes to input before it (time constant 1/(zeta w) = 0.13 s vs 10 s segments), which
# acts like ~1% uncorrelated noise: random error ~ sqrt(0.013 / (2 n_d)) ~ 0.9% at the peak.
# Hence 2% gain and 1.5 deg everywhere in [0.3, 20] Hz, resonance included, and coherence > 0.99.
FN, ZETA, FS, DURATION = 4.0, 0.3, 50.0, 400.0


def _oscillator_record(seed, noise_std=0.0):
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(int(DURATION * FS))
    y = _filter(u, FS, lambda f: _transmissibility(f, FN, ZETA))
    return u, y + noise_std * rng.standard_normal(u.size)


def test_oscillator_gain_phase_coherence():
    u, y = _oscillator_record(seed=2)
    cfg = spectra.WelchConfig.default(FS)
    assert cfg.resolution_hz == pytest.approx(0.1) and cfg.n_segments(u.size) == 79
    freqs, h, coh = spectra.frequency_response(u, y[None, :], cfg)
    f = np.asarray(freqs)
    m = (f >= 0.3) & (f <= 20.0)
    h_true = _transmissibility(f[m], FN, ZETA)
    h_est = np.asarray(h)[0, m]
    np.testing.assert_allclose(np.abs(h_est), np.abs(h_true), rtol=0.02)
    np.testing.assert_allclose(np.degrees(np.angle(h_est / h_true)), 0.0, atol=1.5)
    assert np.asarray(coh)[0, m].min() > 0.99


def test_default_config_on_a_40s_record():
    cfg = spectra.WelchConfig.default(1000.0)
    assert (cfg.nperseg, cfg.noverlap, cfg.window, cfg.detrend) == (10000, 5000, "hann", "constant")
    assert cfg.n_segments(40_000) == 7 and cfg.n_segments(40_001) == 7
    assert np.isclose(cfg.freqs()[2], 0.3) and cfg.n_freqs == 5000


def test_output_noise_lowers_coherence_to_snr_over_one_plus_snr():
    # White output noise with the input's variance: SNR(f) = |H|^2 S_uu / S_nn = |H(f)|^2.
    u, y = _oscillator_record(seed=3, noise_std=1.0)
    cfg = spectra.WelchConfig.default(FS)
    freqs, _, coh = spectra.frequency_response(u, y[None, :], cfg)
    f = np.asarray(freqs)
    m = (f >= 0.3) & (f <= 6.0)                                    # theory 0.5 .. 0.78 here
    snr = np.abs(_transmissibility(f[m], FN, ZETA)) ** 2
    theory = snr / (1 + snr)
    dev = np.asarray(coh)[0, m] - theory
    # Std of a coherence estimate: sqrt(2) gamma (1 - gamma^2) / sqrt(n_d) (Bendat & Piersol),
    # n_d halved for overlapping segments: 5 sigma per bin. The mean over the 58 bins (Hann
    # makes neighbours correlated: ~29 independent) may be off by the bias (1 - gamma^2)^2 / n_d
    # plus 3 sigma of the mean.
    sigma = np.sqrt(2) * np.sqrt(theory) * (1 - theory) / np.sqrt(79 / 2)
    assert np.all(np.abs(dev) < 5 * sigma)
    bias = np.mean((1 - theory) ** 2) / 79
    assert abs(dev.mean()) < bias + 3 * np.sqrt(np.mean(sigma**2) / (m.sum() / 2))


def test_gains_for_responses_layout_and_vmap():
    rng = np.random.default_rng(4)
    t = 400
    platform = rng.standard_normal(t)
    segments = rng.standard_normal((2, t, 3, 6))                   # (B, T, 3, 6)
    segments[1, :, 1, 4] = 2.0 * platform                          # trunk pitch of node 1
    cfg = spectra.WelchConfig(fs=10.0, nperseg=100)
    out = spectra.gains_for_responses(platform, segments, cfg)
    assert out.freqs.shape == (50,) and out.gain.shape == (2, 3, 6, 50)
    assert out.phase_deg.shape == out.coherence.shape == (2, 3, 6, 50)
    np.testing.assert_allclose(out.gain[1, 1, 4], 2.0, rtol=1e-9)
    np.testing.assert_allclose(out.coherence[1, 1, 4], 1.0, rtol=1e-9)
    # vmapping over nodes one at a time gives the same numbers
    per_node = jax.vmap(lambda s: spectra.gains_for_responses(platform, s[None], cfg).gain[0])(
        segments)
    np.testing.assert_allclose(per_node, out.gain, rtol=1e-12)


def test_evaluator_gains_pad_rows_to_a_bucket_and_slice_back():
    """responses_to_gains pads the batch to a power of two (one compiled shape for many grid
    sizes); rows keep their own gains and a diverged row becomes NaN."""
    from mjx_shm.search.evaluate import bucket_rows, responses_to_gains
    from mjx_shm.simulate.engines.rollout import Responses

    x = np.arange(5.0)[:, None]
    assert bucket_rows(x, 8).shape == (8, 1) and bucket_rows(x, 8)[5:].ravel().tolist() == [4] * 3
    assert bucket_rows(np.zeros((8, 2)), 8).shape == (8, 2)
    assert bucket_rows(np.zeros((9, 2)), 8).shape == (16, 2)
    assert bucket_rows(np.zeros((1, 2))).shape == (64, 2)
    assert bucket_rows(np.zeros((141, 2))).shape == (256, 2)
    rng = np.random.default_rng(7)
    t, cfg = 400, spectra.WelchConfig(fs=10.0, nperseg=100)
    platform = rng.standard_normal(t)
    segs = rng.standard_normal((3, t, 3, 6))
    resp = Responses(time=np.arange(t) / 10.0, platform=platform, segments=segs,
                     diverged=np.array([False, True, False]), settle_time=np.zeros(3))
    got = responses_to_gains(resp, cfg)
    assert got.gain.shape == (3, 3, 6, 50)
    for i in (0, 2):
        one = spectra.gains_for_responses(platform, segs[i:i + 1], cfg)
        np.testing.assert_allclose(got.gain[i], np.asarray(one.gain)[0], rtol=1e-12)
        np.testing.assert_allclose(got.coherence[i], np.asarray(one.coherence)[0], rtol=1e-12)
    assert np.isnan(got.gain[1]).all()


def test_band_mask_is_half_open():
    freqs = np.arange(1, 101) * 0.1                                 # 0.1 .. 10 Hz
    m = np.asarray(spectra.band_mask(freqs, 0.0, 8.0))
    assert m.sum() == 80 and m[79] and not m[80]
    m = np.asarray(spectra.band_mask(freqs, 0.3, 8.0))
    assert not m[2] and m[3]


def test_config_validation():
    with pytest.raises(ValueError, match="noverlap"):
        spectra.WelchConfig(fs=10.0, nperseg=10, noverlap=10)
    with pytest.raises(ValueError, match="detrend"):
        spectra.WelchConfig(fs=10.0, nperseg=10, detrend="quadratic")
    with pytest.raises(ValueError, match="shorter than one segment"):
        spectra.frequency_response(np.zeros(5), np.zeros((1, 5)), spectra.WelchConfig(fs=1.0, nperseg=10))


def test_table_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    freqs = np.array([0.1, 0.2, 0.3])
    gain, phase, coh = (rng.random((2, 3, 6, 3)) for _ in range(3))
    df = table.gains_to_table("lateral", freqs, gain, phase, coh, node_ids=[7, 9])
    assert list(df.columns) == list(table.COLUMNS) and len(df) == 2 * 3 * 6 * 3
    row = df[(df.node == 9) & (df.segment == "trunk") & (df.dof == "yaw") & (df.freq_hz == 0.2)]
    assert row.gain.item() == gain[1, 1, 5, 1]
    table.write_gains(df, tmp_path / "g.parquet", {"synthetic": "true"})
    back, meta = table.read_gains(tmp_path / "g.parquet")
    assert meta == {"units": table.UNITS_TEXT, "synthetic": "true"}
    arr = table.table_to_arrays(back, "lateral")
    np.testing.assert_array_equal(arr.node, [7, 9])
    np.testing.assert_array_equal(arr.freqs, freqs)
    for a, b in ((arr.gain, gain), (arr.phase_deg, phase), (arr.coherence, coh)):
        np.testing.assert_array_equal(a, b)
    # a subset of channels: the rest comes back nan
    part = table.table_to_arrays(back[back.dof == "y"], "lateral")
    assert np.isnan(part.gain[:, :, 0]).all() and not np.isnan(part.gain[:, :, 1]).any()
    assert table.units_for_dof("z") == "m/m" and table.units_for_dof("roll") == "rad/m"


def _timeseries(fs=20.0, duration=40.0, axis="x", with_sim=False):
    """Long-format series: platform u, head x = 1.5 u (m), trunk pitch = -3 u (rad): exact gains."""
    rng = np.random.default_rng(6)
    n = int(duration * fs)
    time = np.arange(n) / fs
    rows = []
    for sim in ((0, 1) if with_sim else (None,)):
        u = rng.standard_normal(n)
        chans = {("platform", axis): u, ("head", "x"): 1.5 * u, ("trunk", "pitch"): -3.0 * u}
        for (seg, dof), v in chans.items():
            part = pd.DataFrame({"time": time, "segment": seg, "dof": dof, "value": v})
            if sim is not None:
                part["sim"] = sim
            rows.append(part)
    df = pd.concat(rows, ignore_index=True)
    # simulate.timeseries writes segment/dof as categoricals with unobserved categories
    cats = {"segment": pd.CategoricalDtype(["platform", "head", "trunk", "pelvis"]),
            "dof": pd.CategoricalDtype(["x", "y", "z", "roll", "pitch", "yaw"])}
    return df.astype(cats) if with_sim else df


@pytest.mark.parametrize("with_sim", [False, True])
def test_gains_cli_round_trip(tmp_path, with_sim):
    ts_path, out = tmp_path / "ts.parquet", tmp_path / "gains.parquet"
    _timeseries(with_sim=with_sim).to_parquet(ts_path)
    assert cli.main(["gains", str(ts_path), "--out", str(out)]) == 0
    df, meta = table.read_gains(out)
    assert meta["motion"] == "fore_aft" and meta["units"] == table.UNITS_TEXT
    assert set(df.motion) == {"fore_aft"}
    assert set(zip(df.segment, df.dof)) == {("head", "x"), ("trunk", "pitch")}  # only those present
    assert sorted(df.node.unique()) == ([0, 1] if with_sim else [0])
    assert df.freq_hz.min() == pytest.approx(0.1) and df.freq_hz.nunique() == 100
    arr = table.table_to_arrays(df, "fore_aft")
    np.testing.assert_allclose(arr.gain[:, 0, 0], 1.5, rtol=1e-9)
    np.testing.assert_allclose(arr.gain[:, 1, 4], 3.0, rtol=1e-9)
    np.testing.assert_allclose(arr.phase_deg[:, 0, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(arr.phase_deg[:, 1, 4]), 180.0, atol=1e-6)
    np.testing.assert_allclose(arr.coherence[:, [0, 1], [0, 4]], 1.0, rtol=1e-9)


def test_gains_cli_errors(tmp_path, capsys):
    ts = _timeseries()
    bad = tmp_path / "bad.parquet"
    ts[ts.segment != "platform"].to_parquet(bad)
    assert cli.main(["gains", str(bad), "--out", str(tmp_path / "o.parquet")]) == 2
    assert "no platform input" in capsys.readouterr().err
    two = pd.concat([ts, ts[ts.segment == "platform"].assign(dof="z")])
    two.to_parquet(bad)
    assert cli.main(["gains", str(bad), "--out", str(tmp_path / "o.parquet")]) == 2
    assert "--motion" in capsys.readouterr().err
    assert cli.main(["gains", str(bad), "--out", str(tmp_path / "o.parquet"), "--motion", "vertical"]) == 0
    assert table.read_gains(tmp_path / "o.parquet")[1]["motion"] == "vertical"
    jitter = ts.copy()
    jitter.loc[jitter.time == jitter.time.unique()[5], "time"] += 1e-4
    jitter.to_parquet(bad)
    assert cli.main(["gains", str(bad), "--out", str(tmp_path / "o.parquet")]) == 2
    assert "not uniformly sampled" in capsys.readouterr().err


# ---- ensembles of records (issue 24) -------------------------------------------------------

def test_ensemble_of_one_record_is_the_single_record_estimate():
    rng = np.random.default_rng(3)
    u = rng.standard_normal(600)
    y = 0.7 * np.roll(u, 2)[None, :] + 0.1 * rng.standard_normal((4, 600))
    cfg = spectra.WelchConfig(fs=20.0, nperseg=100)
    f1, h1, c1 = spectra.frequency_response(u, y, cfg)
    fk, hk, ck = spectra.ensemble_frequency_response(u[None], y[:, None], cfg)
    np.testing.assert_array_equal(f1, fk)
    np.testing.assert_allclose(hk, h1, rtol=1e-14, atol=0)
    np.testing.assert_allclose(ck, c1, rtol=1e-14, atol=1e-15)


def test_ensemble_equals_scipy_on_the_pooled_segments():
    """K records: H1 and coherence from SciPy's periodograms of every segment of every record,
    averaged together (what one long record with those segments would give)."""
    rng = np.random.default_rng(4)
    fs, n, k, nper, nover = 20.0, 430, 3, 128, 64
    u = rng.standard_normal((k, n))
    y = 0.5 * np.roll(u, 3, axis=-1)[None] + 0.2 * rng.standard_normal((2, k, n))   # (2, K, T)
    cfg = spectra.WelchConfig(fs=fs, nperseg=nper, noverlap=nover)
    freqs, h, coh = spectra.ensemble_frequency_response(u, y, cfg)
    kw = dict(fs=fs, window="hann", nperseg=nper, noverlap=0, detrend="constant")
    starts = range(0, n - nper + 1, nper - nover)
    segs = [(u[r, s:s + nper], y[:, r, s:s + nper]) for r in range(k) for s in starts]
    p_uy = np.mean([ss.csd(us[None], ys, **kw)[1] for us, ys in segs], axis=0)[:, 1:]
    p_uu = np.mean([ss.welch(us, **kw)[1] for us, _ in segs], axis=0)[1:]
    p_yy = np.mean([ss.welch(ys, **kw)[1] for _, ys in segs], axis=0)[:, 1:]
    np.testing.assert_allclose(freqs, ss.welch(u[0, :nper], **kw)[0][1:])
    np.testing.assert_allclose(h, p_uy / p_uu, rtol=_SCIPY_RTOL)
    np.testing.assert_allclose(coh, np.abs(p_uy) ** 2 / (p_uu * p_yy), rtol=_SCIPY_RTOL)
    assert len(segs) == k * cfg.n_segments(n)


def test_ensemble_rejects_mismatched_records():
    cfg = spectra.WelchConfig(fs=20.0, nperseg=100)
    with pytest.raises(ValueError, match="u must be"):
        spectra.ensemble_frequency_response(np.zeros((2, 300)), np.zeros((3, 300)), cfg)
    with pytest.raises(ValueError, match="shorter than one segment"):
        spectra.ensemble_frequency_response(np.zeros((2, 50)), np.zeros((1, 2, 50)), cfg)


def test_gains_cli_refuses_a_diverged_sim_or_keeps_it_flagged(tmp_path, capsys):
    # Issue 32: `gains` once wrote an all-zero table of a diverged run with exit 0 and no flag.
    ts = _timeseries(with_sim=True)
    ts["diverged"] = ts["sim"] == 1
    ts.loc[ts.diverged & (ts.segment != "platform"), "value"] = np.nan
    path, out = tmp_path / "ts.parquet", tmp_path / "gains.parquet"
    ts.to_parquet(path)
    assert cli.main(["gains", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "sim 1: its rows have diverged = true" in err
    assert "--keep-diverged" in err and not out.exists()
    assert cli.main(["gains", str(path), "--out", str(out), "--keep-diverged"]) == 0
    df, meta = table.read_gains(out)
    assert meta["diverged"] == "true"
    bad, good = df[df.node == 1], df[df.node == 0]
    assert bad.diverged.all() and bad[["gain", "phase_deg", "coherence"]].isna().all().all()
    assert not good.diverged.any()
    arr = table.table_to_arrays(good, "fore_aft")
    np.testing.assert_allclose(arr.gain[0, 0, 0], 1.5, rtol=1e-9)   # the valid sim's own gains


def test_noise_free_float32_coherence_stays_within_one():
    """A noise-free channel's coherence is 1 up to round-off; in float32 (the GPU's records)
    round-off took it above 1, which made a written reference invalid. It is clipped at 1,
    and the rest of the bins keep their value (SciPy's to _SCIPY_RTOL in float64)."""
    rng = np.random.default_rng(0)
    u = rng.standard_normal(2000)
    y = np.stack([np.roll(u, k) * (0.3 + k) for k in range(6)])[None]       # (1, 6, T)
    cfg = spectra.WelchConfig(fs=20.0, nperseg=128)
    _, _, coh32 = spectra.frequency_response(u.astype(np.float32), y.astype(np.float32), cfg)
    coh32 = np.asarray(coh32)
    assert coh32.max() <= 1.0 and (coh32 == 1.0).sum() > 0 and coh32.min() > 0.9
    _, _, coh64 = spectra.frequency_response(u, y, cfg)
    _, c_ref = ss.coherence(u[None, None, :], y, fs=20.0, window="hann", nperseg=128)
    np.testing.assert_allclose(np.asarray(coh64), np.minimum(c_ref[..., 1:], 1.0),
                               rtol=_SCIPY_RTOL)

"""Reference gains: loading errors, synthetic flag round trip, interpolation onto the model grid."""

import json

import numpy as np
import pandas as pd
import pytest

from mjx_shm.criterion import reference
from mjx_shm.model import names


def _table(motion="fore_aft", freqs=(0.3, 1.0, 4.0, 8.0), gain_of_f=lambda f: 1.0 + 0.5 * f):
    """Every segment x required dof of `motion`, gain a function of frequency."""
    rows = [dict(motion=motion, segment=s, dof=d, freq_hz=f, gain=gain_of_f(f), phase_deg=-10 * f,
                 coherence=0.9)
            for s in names.RESPONSE_SEGMENTS for d in names.REQUIRED_DOFS[motion] for f in freqs]
    return pd.DataFrame(rows)


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
@pytest.mark.parametrize("synthetic", [True, False])
def test_write_load_round_trip(tmp_path, suffix, synthetic):
    path = tmp_path / f"ref{suffix}"
    df = _table()
    reference.write_reference(df, path, synthetic=synthetic, meta={"seed": 3})
    ref = reference.load_reference(path)
    assert ref.synthetic is synthetic and ref.path == path
    assert ref.meta["seed"] == "3" and "synthetic" not in ref.table.columns
    pd.testing.assert_frame_equal(ref.table, reference.validate_reference(df), check_dtype=False)


def test_csv_without_flag_is_measured(tmp_path):
    path = tmp_path / "measured.csv"
    _table().to_csv(path, index=False)
    ref = reference.load_reference(path)
    assert ref.synthetic is False and ref.meta == {}
    (tmp_path / "measured.csv.meta.json").write_text(json.dumps({"subject": "12"}))
    assert reference.load_reference(path).meta == {"subject": "12"}


def test_load_errors_name_the_file_and_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        reference.load_reference(tmp_path / "nope.csv")
    path = tmp_path / "bad.csv"
    _table().drop(columns="gain").to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"bad\.csv: missing column\(s\) \['gain'\]"):
        reference.load_reference(path)
    df = _table().astype({"gain": object})
    df.loc[2, "gain"] = "high"
    df.to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"bad\.csv: column 'gain' has non-numeric values, e.g. 'high'"):
        reference.load_reference(path)
    df = _table()
    df.loc[0, "gain"] = -0.1
    df.to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"negative gain -0.1 \(fore_aft/head/x at 0.3 Hz\)"):
        reference.load_reference(path)
    _table().assign(segment="neck").to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"unknown segment name\(s\) \['neck'\]"):
        reference.load_reference(path)
    _table().assign(motion="heave").to_csv(path, index=False)
    with pytest.raises(ValueError, match="unknown motion"):
        reference.load_reference(path)
    pd.concat([_table(), _table().iloc[:1]]).to_csv(path, index=False)
    with pytest.raises(ValueError, match="duplicate rows"):
        reference.load_reference(path)
    _table().assign(synthetic="maybe").to_csv(path, index=False)
    with pytest.raises(ValueError, match="synthetic must be true/false"):
        reference.load_reference(path)
    (tmp_path / "ref.xlsx").write_text("")
    with pytest.raises(ValueError, match="unsupported format"):
        reference.load_reference(tmp_path / "ref.xlsx")


def test_missing_required_gain_names_motion_segment_dof(tmp_path):
    df = _table("lateral")
    df = df[~((df.segment == "trunk") & (df.dof == "roll"))]
    path = tmp_path / "lat.parquet"
    reference.write_reference(df, path, synthetic=False)
    ref = reference.load_reference(path)
    with pytest.raises(ValueError, match=r"lat\.parquet: missing required gain motion=lateral "
                                         r"segment=trunk dof=roll"):
        reference.reference_arrays(ref, "lateral", np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="motion=vertical segment=head dof=z"):
        reference.reference_arrays(ref, "vertical", np.array([1.0, 2.0]))


def test_interpolation_onto_model_grid():
    # Reference on 0.3, 1, 4, 8 Hz with gain linear in f: linear interpolation is exact.
    ref = reference.Reference(reference.validate_reference(_table()), synthetic=True)
    freqs = np.arange(3, 101) * 0.1                                 # 0.3 .. 10 Hz model bins
    arr = reference.reference_arrays(ref, "fore_aft", freqs, band=(0.25, 8.0))
    assert arr.shape == (3, 6, freqs.size)
    inside = freqs <= 8.0 + 1e-9
    x, pitch = names.DOFS.index("x"), names.DOFS.index("pitch")
    for j in (x, pitch):
        np.testing.assert_allclose(arr[:, j, inside], (1.0 + 0.5 * freqs[inside])[None, :].repeat(3, 0),
                                   rtol=1e-12)
        assert np.isnan(arr[:, j, ~inside]).all()                   # beyond 8 Hz: not measured
    assert np.isnan(arr[:, names.DOFS.index("z")]).all()            # absent, not required
    phase = reference.reference_arrays(ref, "fore_aft", freqs, band=(0.25, 8.0), column="phase_deg")
    np.testing.assert_allclose(phase[0, x, inside], -10 * freqs[inside], rtol=1e-12)


def test_interpolation_between_uneven_points():
    df = _table(freqs=(0.3, 1.0, 8.0), gain_of_f=lambda f: {0.3: 1.0, 1.0: 3.0, 8.0: 0.5}[f])
    arr = reference.reference_arrays(df, "fore_aft", np.array([0.3, 0.65, 1.0, 4.5, 8.0]),
                                     band=(0.25, 8.0))
    np.testing.assert_allclose(arr[2, 0], [1.0, 2.0, 3.0, 1.75, 0.5], rtol=1e-12)


def test_band_outside_reference_range_is_an_error():
    ref = reference.validate_reference(_table())                    # measured from 0.3 Hz
    freqs = np.arange(1, 81) * 0.1
    with pytest.raises(ValueError, match=r"measured on \[0.3, 8\] Hz .* outside it: 0.1, 0.2 Hz"):
        reference.reference_arrays(ref, "fore_aft", freqs)          # default band (0, 8]
    arr = reference.reference_arrays(ref, "fore_aft", freqs, band=(0.25, 8.0))
    assert np.isnan(arr[0, 0, :2]).all() and np.isfinite(arr[0, 0, 2:]).all()
    # bins a rounding error away from the reference's ends count as inside
    edge = np.array([0.3 * (1 - 1e-12), 8.0 * (1 + 1e-12)])
    np.testing.assert_allclose(reference.reference_arrays(ref, "fore_aft", edge)[0, 0],
                               [1.15, 5.0], rtol=1e-9)


@pytest.mark.parametrize("change, match", [
    (lambda df: df.assign(gain=0.0), r"every gain is 0 \(rows 0-23\)"),
    (lambda df: df.assign(gain=np.where((df.segment == "trunk") & (df.dof == "pitch"), 0.0,
                                        df.gain)),
     r"gain fore_aft/trunk/pitch is 0 at every frequency \(rows 12-15\); the criterion needs it"),
    (lambda df: df.assign(coherence=np.where(df.index == 7, 1.25, df.coherence)),
     r"coherence 1.25 outside \[0, 1\] \(row 7: fore_aft/head/pitch at 8.0 Hz\)"),
    (lambda df: df.assign(coherence=np.where(df.index == 3, -0.5, df.coherence)),
     r"coherence -0.5 outside \[0, 1\] \(row 3"),
    (lambda df: df.assign(gain=np.where(df.index == 5, np.inf, df.gain)),
     r"column 'gain' has a missing or non-finite value \(row 5: fore_aft/head/pitch at 1.0 Hz\)"),
    (lambda df: df.assign(freq_hz=np.where(df.index == 4, -1.0, df.freq_hz)),
     r"negative frequency in freq_hz \(row 4: fore_aft/head/pitch at -1.0 Hz\)"),
    (lambda df: df.assign(diverged=df.segment == "pelvis"),
     r"8 rows come from a diverged simulation \(column diverged is true, rows 16-23\); a "
     r"diverged run is no reference"),
])
def test_impossible_references_are_refused_naming_the_row(tmp_path, change, match):
    # Issue 32: all gains 0 (a diverged run's table) once scored 174004 without a word, and a
    # coherence above 1 was accepted. _table() rows: head x, head pitch, trunk x, trunk
    # pitch, pelvis x, pelvis pitch, 4 bins each (0.3, 1, 4, 8 Hz).
    path = tmp_path / "ref.csv"
    change(_table()).to_csv(path, index=False)
    with pytest.raises(ValueError, match=rf"reference file .*ref\.csv: {match}"):
        reference.load_reference(path)


def test_a_false_diverged_column_and_round_off_coherence_pass(tmp_path):
    df = _table().assign(diverged=False, coherence=1.0 + 1e-12)
    ref = reference.validate_reference(df)
    # a float32 (GPU) synthetic reference's noise-free channel: 1 + 2^-26
    reference.validate_reference(_table().assign(coherence=1.0000000149011612))
    with pytest.raises(ValueError, match="coherence 1.0001 outside"):
        reference.validate_reference(_table().assign(coherence=1.0001))
    assert "diverged" not in ref.columns and len(ref) == len(df)

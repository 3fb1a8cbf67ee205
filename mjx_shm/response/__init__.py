"""Seat-to-body gains: Welch H1 spectra (JAX), the tidy gains table, and the `gains` CLI."""

from mjx_shm.response.spectra import (
    DEFAULT_OVERLAP,
    DEFAULT_SEGMENT_S,
    GainsArrays,
    WelchConfig,
    band_mask,
    frequency_response,
    gain_phase,
    gains_for_responses,
)
from mjx_shm.response.table import (
    COLUMNS,
    UNITS_TEXT,
    TableArrays,
    channels_to_table,
    gains_to_table,
    read_gains,
    read_table,
    table_to_arrays,
    units_for_dof,
    write_gains,
    write_table,
)

__all__ = [
    "COLUMNS", "DEFAULT_OVERLAP", "DEFAULT_SEGMENT_S", "GainsArrays", "TableArrays", "UNITS_TEXT",
    "WelchConfig", "band_mask", "channels_to_table", "frequency_response", "gain_phase",
    "gains_for_responses", "gains_to_table", "read_gains", "read_table", "table_to_arrays",
    "units_for_dof", "write_gains", "write_table",
]

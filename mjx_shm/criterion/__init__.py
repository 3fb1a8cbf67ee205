"""Fit criteria (thesis Eqs 3.2-3.7 and 6.1-6.4) and reference gains I/O."""

from mjx_shm.criterion.criteria import (
    ANALYSED_RANGE,
    CRITERIA,
    DEFAULT_BAND,
    get_criterion,
    new_criterion,
    original_criterion,
)
from mjx_shm.criterion.reference import (
    Reference,
    load_reference,
    reference_arrays,
    validate_reference,
    write_reference,
)

__all__ = [
    "ANALYSED_RANGE", "CRITERIA", "DEFAULT_BAND", "Reference", "get_criterion", "load_reference",
    "new_criterion", "original_criterion", "reference_arrays", "validate_reference",
    "write_reference",
]

"""The reflectance model: Lafortune lobes (+ residual), one source of truth.

The simulator renders with it, the fitting fits it, and the viewer's shaders
are generated from the constants defined here.
"""

from .constants import BASE_MIN, EXPONENT_MAX, EXPONENT_MIN, MAX_LOBES
from .lafortune import (
    LafortuneParams,
    brdf,
    btf_value,
    lobe_base,
    lobe_value,
    lobe_value_and_grad,
    normalise_first_lobe,
)

__all__ = [
    "BASE_MIN",
    "EXPONENT_MAX",
    "EXPONENT_MIN",
    "MAX_LOBES",
    "LafortuneParams",
    "brdf",
    "btf_value",
    "lobe_base",
    "lobe_value",
    "lobe_value_and_grad",
    "normalise_first_lobe",
]

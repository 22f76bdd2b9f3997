"""Options of the fit and the status codes it reports.

:class:`FitOptions` is :class:`btfkit.config.LafortuneFitConfig` (its fields,
defaults, ranges and help are defined there once) with what the fit needs
beside them: one frozen value holds every knob of every mode so that a
tile's job is fully described by (cube, tile, options) — the same on a local
process pool and on a Dask worker — and so that a resumed run can check it
is continuing the same fit (:meth:`FitOptions.fingerprint`).
"""

from __future__ import annotations

import enum
import hashlib
import json

import numpy as np
from pydantic import ValidationError

from ..config.loading import format_validation_error
from ..config.models import DEFAULT_STARTS, FIT_MODES, FittingConfig, LafortuneFitConfig
from ..errors import FitError

__all__ = ["DEFAULT_STARTS", "GRID_STARTS", "MODES", "CRITERIA", "FitOptions", "FitStatus"]

#: Extra single-lobe starts screened by the tile modes (one cost evaluation
#: each; the batched solver evaluates them for all texels at once): mirror lobes with C_y/C_x ratios
#: 1, 2/3, 1/3 and their transposes, exponents a half decade apart.
GRID_STARTS: tuple = tuple(
    ((cx, cy, 1.0), n)
    for n in (3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
    for cx, cy in ((-1.0, -1.0), (-1.0, -2 / 3), (-2 / 3, -1.0), (-1.0, -1 / 3), (-1 / 3, -1.0))
)


#: Speed/accuracy modes, fastest first.
MODES = FIT_MODES
#: Model-selection criteria (None: fit exactly ``n_lobes`` lobes).
CRITERIA = ("bic", "tolerance")


class FitStatus(enum.IntEnum):
    """How a texel's fit ended (stored as int8 in the results)."""

    CONVERGED = 0  #: the local solver met its tolerance
    MAX_EVALS = 1  #: the local solver used its evaluation budget; best point kept
    STOPPED = 2  #: the solver stopped early (round-off, failure); best point kept
    DIFFUSE_ONLY = 3  #: ``n_lobes`` is 0, or too few valid samples for a lobe
    BLACK = 4  #: no positive valid value: all ρ = 0
    NO_DATA = 5  #: no valid sample: all ρ = 0


class FitOptions(LafortuneFitConfig):
    """Options of the Lafortune fit, per texel and per cube: the fields of
    :class:`btfkit.config.LafortuneFitConfig` (see their descriptions, or
    docs/configuration.md).  A value out of range raises :class:`FitError`
    naming the field."""

    def __init__(self, **values):
        try:
            super().__init__(**values)
        except ValidationError as e:
            raise FitError(format_validation_error("FitOptions", e)) from None

    @classmethod
    def from_config(cls, config: FittingConfig | None = None, *, cos_included: bool = True, **overrides) -> "FitOptions":
        """The options a fit stage configuration (``btfkit fit`` and ``[fit]`` of a run) sets, then ``overrides``."""
        return cls(**{**(config or FittingConfig()).lafortune(cos_included), **overrides})

    @property
    def aniso(self) -> bool:
        """Whether a fixed-structure fit leaves C_x and C_y free."""
        return self.isotropic is not True

    def replace(self, **changes) -> "FitOptions":
        """These options with ``changes`` (validated like a new value)."""
        return type(self)(**{**dict(self), **changes})

    def to_dict(self) -> dict:
        """JSON-safe dict of every option (tuples as lists)."""
        d = self.model_dump()
        d["starts"] = [[list(map(float, c)), float(n)] for c, n in self.starts]
        d["dtype"] = str(np.dtype(self.dtype))
        return d

    def fingerprint(self) -> str:
        """A hash of the options that change results (a resumed run must match)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

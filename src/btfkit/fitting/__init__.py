"""btfkit.fitting: per-texel Lafortune lobes, a residual, model selection, scale-out.

Entry points: :func:`fit_cube` (a whole cube, tiles on local cores or a
Dask cluster, resumable), :func:`fit_tile_samples` (one tile in memory),
:func:`fit_texel` (one texel by nlopt).  See docs/fitting.md.
"""

from .driver import fit_cube
from .lafortune_fit import TexelFit, fit_texel, fit_texels, n_parameters
from .modes import TileFit, fit_tile_samples
from .options import DEFAULT_STARTS, FitOptions, FitStatus
from .samples import TileSamples, tile_samples

__all__ = [
    "DEFAULT_STARTS",
    "FitOptions",
    "FitStatus",
    "TexelFit",
    "TileFit",
    "TileSamples",
    "fit_cube",
    "fit_texel",
    "fit_texels",
    "fit_tile_samples",
    "n_parameters",
    "tile_samples",
]

"""Options of the fit and the status codes it reports.

One frozen dataclass holds every knob of every mode so that a tile's job is
fully described by (cube, tile, options) — the same on a local process pool
and on a Dask worker — and so that a resumed run can check it is continuing
the same fit (:meth:`FitOptions.fingerprint`).
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
from dataclasses import dataclass

import nlopt
import numpy as np

from ..errors import FitError
from ..reflectance import EXPONENT_MAX, EXPONENT_MIN, MAX_LOBES

__all__ = ["DEFAULT_STARTS", "GRID_STARTS", "MODES", "CRITERIA", "FitOptions", "FitStatus"]

#: Initial single-lobe guesses ((C_x, C_y, C_z), n): standard (mirror)
#: reflection at exponents a decade apart, two anisotropic lobes and a
#: retro-reflective one.
DEFAULT_STARTS: tuple = (
    ((-1.0, -1.0, 1.0), 3.0),
    ((-1.0, -1.0, 1.0), 30.0),
    ((-1.0, -1.0, 1.0), 300.0),
    ((-1.0, -1.0, 1.0), 3000.0),
    ((-1.0, -0.5, 1.0), 30.0),
    ((-0.5, -1.0, 1.0), 30.0),
    ((1.0, 1.0, 1.0), 10.0),
)

#: Extra single-lobe starts screened by the tile modes (one cost evaluation
#: each; the batched solver evaluates them for all texels at once): mirror lobes with C_y/C_x ratios
#: 1, 2/3, 1/3 and their transposes, exponents a half decade apart.
GRID_STARTS: tuple = tuple(
    ((cx, cy, 1.0), n)
    for n in (3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
    for cx, cy in ((-1.0, -1.0), (-1.0, -2 / 3), (-2 / 3, -1.0), (-1.0, -1 / 3), (-1 / 3, -1.0))
)


#: Speed/accuracy modes, fastest first.
MODES = ("fast", "balanced", "accurate")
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


@dataclass(frozen=True)
class FitOptions:
    """Options of the Lafortune fit, per texel and per cube.

    Model:
    n_lobes: lobes per texel (0–3); with ``select`` the most lobes tried.
    isotropic: True ties C_x = C_y in every lobe, False leaves them free,
    None lets ``select`` choose (without ``select`` None means False).
    cos_included: the cube's values are f_r·cos θ_i.
    max_lobe_albedo: bound on α = ρ_s·2π/(n₁ + 2), the light fraction the
    lobes reflect at normal incidence (energy conservation: 1 for values in
    sr⁻¹, the cube's unit); None leaves ρ_s unbounded above.

    Mode (see docs/fitting.md for the measured trade):
    mode: "accurate" — nlopt per texel, ``n_refine`` local runs from the
    best of the screened starts; "balanced" — the fast solver's result,
    then one nlopt run per texel from it; "fast" — a batched
    Levenberg–Marquardt solver over all texels of a tile at once, on
    reduced problems and then on every direction (below), warm-started
    from the best start and then from the texel's neighbours; with ``clusters`` > 0
    instead k-means materials per tile, lobes per cluster by nlopt and only
    ρ_d, ρ_s per texel.
    fast_directions: size of the fast solver's reduced problems: the
    stratified subset (by mirror angle, seeded) of exact samples on which it
    screens its starts and takes its first pass, and the number of
    direction groups (cells in p = ω_i ⊙ ω_r) whose pseudo-samples stand
    for every other direction in the second pass;
    fast_highlight_directions: directions per texel, those where its lobes
    from the first pass are largest, taken one by one in the second pass.
    With no more directions than the two together, every pass uses all of
    them; ρ is always solved on all.
    fast_iterations: Levenberg–Marquardt iterations per pass (at most; the
    first pass, when a second follows, at most 10; a texel stops when its
    step or cost change is below ``xtol_rel``, or its cost decrease below
    10⁻³ of the noise variance cost/values).
    fast_refine_iterations: when the passes ran on reduced problems, at
    most this many LM iterations on every direction for the texels whose
    Gauss–Newton step with the exact gradient would lower the cost by more
    than one noise variance (0: none, and no check).
    clusters: materials per tile in the clustered variant of "fast".

    Model selection:
    select: None, "bic" (Schwarz's criterion with the noise variance
    profiled out) or "tolerance" (the simplest model whose relative RMSE is
    ≤ ``tolerance``), chosen per texel over 0..n_lobes lobes, iso/aniso.
    tolerance: relative RMSE target of "tolerance" (and of the residual rank
    when ``residual_rank`` is None).
    residual_rank: rank k of the residual s(x)·H(ω_i, ω_r) (0: none);
    None chooses it (≤ ``residual_max_rank``) by ``select``'s criterion
    (BIC when ``select`` is None).

    nlopt (accurate and balanced):
    algorithm: an nlopt local algorithm name (``LD_*`` with the analytic
    gradient, ``LN_*`` derivative-free).  The default, LD_SLSQP, refining
    the two best-screened starts, leaves the fewest texels in a wrong basin:
    on noisy glossy data (60-sample dome, 400-pair Bonn subsample) 0.3–1.3%
    of texels end with a residual above the χ² 99.9% quantile, against
    0.7–3% for LD_LBFGS, which needs about 25% fewer evaluations (~100 per
    texel against ~125); LN_BOBYQA needs over twice as many.
    max_evals: objective evaluations per local run.
    xtol_rel: relative step tolerance of the local runs; the same value is
    used as absolute tolerance for variables near zero.
    starts: single-lobe initial guesses ((C_x, C_y, C_z), n); lobe j > 1 of a
    multi-lobe start takes guess (i + j) mod len(starts) at 0.9 times its C.
    random_starts: extra starts with C uniform in [−1, 1]³ and log n uniform,
    drawn once from ``seed`` (the same for every texel, whatever the tiling).
    n_refine: how many of the screened starts are refined locally.

    holdout: fraction of view and of light directions left out of the fit
    (every pair with a held-out view or light is masked; chosen by
    ``holdout_seed``, see :func:`btfkit.fitting.factorize.holdout_split`),
    so that the error at them measures interpolation.
    subtract_basis: a fit folder whose basis (tabulated at the fitted pairs)
    is subtracted from the values before the lobes are fitted: the lobes of
    a hybrid refitted to what its basis leaves.

    seed: every random choice (starts, direction subsets, k-means).
    dtype: output float dtype ("float64" or "float32").
    """

    n_lobes: int = 1
    cos_included: bool = True
    isotropic: bool | None = False
    max_lobe_albedo: float | None = 1.0
    mode: str = "accurate"
    fast_directions: int = 256
    fast_highlight_directions: int = 256
    fast_refine_iterations: int = 3
    fast_iterations: int = 30
    clusters: int = 0
    select: str | None = None
    tolerance: float | None = None
    residual_rank: int | None = 0
    residual_max_rank: int = 8
    algorithm: str = "LD_SLSQP"
    max_evals: int = 200
    xtol_rel: float = 1e-7
    starts: tuple = DEFAULT_STARTS
    random_starts: int = 0
    n_refine: int = 2
    holdout: float = 0.0
    holdout_seed: int = 0
    subtract_basis: str | None = None
    seed: int = 0
    dtype: str = "float64"

    def __post_init__(self):
        if not 0 <= self.n_lobes <= MAX_LOBES:
            raise FitError(f"FitOptions.n_lobes: {self.n_lobes} not in 0..{MAX_LOBES}")
        if self.mode not in MODES:
            raise FitError(f"FitOptions.mode: {self.mode!r} is not one of {', '.join(MODES)}")
        if self.isotropic not in (True, False, None):
            raise FitError(f"FitOptions.isotropic: {self.isotropic!r} is not True, False or None")
        if self.select is not None and self.select not in CRITERIA:
            raise FitError(f"FitOptions.select: {self.select!r} is not None or one of {', '.join(CRITERIA)}")
        if self.tolerance is not None and not (0.0 < self.tolerance < math.inf):
            raise FitError(f"FitOptions.tolerance: {self.tolerance} is not a positive number")
        if self.select == "tolerance" and self.tolerance is None:
            raise FitError("FitOptions.tolerance: select='tolerance' needs a tolerance")
        if self.residual_rank is not None and self.residual_rank < 0:
            raise FitError(f"FitOptions.residual_rank: {self.residual_rank} < 0")
        if self.residual_max_rank < 1:
            raise FitError(f"FitOptions.residual_max_rank: {self.residual_max_rank} < 1")
        if self.fast_directions < 8:
            raise FitError(f"FitOptions.fast_directions: {self.fast_directions} < 8")
        if self.fast_highlight_directions < 0:
            raise FitError(f"FitOptions.fast_highlight_directions: {self.fast_highlight_directions} < 0")
        if self.fast_refine_iterations < 0:
            raise FitError(f"FitOptions.fast_refine_iterations: {self.fast_refine_iterations} < 0")
        if self.fast_iterations < 1:
            raise FitError(f"FitOptions.fast_iterations: {self.fast_iterations} < 1")
        if self.clusters < 0:
            raise FitError(f"FitOptions.clusters: {self.clusters} < 0")
        name = str(self.algorithm)
        # AUGLAG needs a subsidiary optimiser and constraints this fit has not
        if not hasattr(nlopt, name) or not name.startswith(("LD_", "LN_")) or "AUGLAG" in name:
            raise FitError(f"FitOptions.algorithm: {self.algorithm!r} is not an nlopt local algorithm")
        if self.max_evals < 1:
            raise FitError(f"FitOptions.max_evals: {self.max_evals} < 1")
        if not (0.0 < self.xtol_rel < 1.0):
            raise FitError(f"FitOptions.xtol_rel: {self.xtol_rel} not in (0, 1)")
        if self.n_refine < 1:
            raise FitError(f"FitOptions.n_refine: {self.n_refine} < 1")
        if self.max_lobe_albedo is not None and not self.max_lobe_albedo > 0:
            raise FitError(f"FitOptions.max_lobe_albedo: {self.max_lobe_albedo} is not > 0")
        if not 0.0 <= self.holdout < 1.0:
            raise FitError(f"FitOptions.holdout: {self.holdout} not in [0, 1)")
        if self.random_starts < 0:
            raise FitError(f"FitOptions.random_starts: {self.random_starts} < 0")
        if self.dtype not in ("float64", "float32", np.float64, np.float32):
            raise FitError(f"FitOptions.dtype: {self.dtype!r} is not float64 or float32")
        if self.n_lobes > 0 and len(self.starts) + self.random_starts == 0:
            raise FitError("FitOptions.starts: no start for a lobe fit")
        for i, start in enumerate(self.starts):
            try:
                c, n = start
                c = np.asarray(c, dtype=np.float64)
                n = float(n)
            except (TypeError, ValueError):
                raise FitError(f"FitOptions.starts[{i}]: expected ((Cx, Cy, Cz), n)") from None
            if c.shape != (3,) or not np.all(np.isfinite(c)) or not np.max(np.abs(c)) > 0:
                raise FitError(f"FitOptions.starts[{i}]: C must be 3 finite values, not all zero")
            if not EXPONENT_MIN <= n <= EXPONENT_MAX:
                raise FitError(f"FitOptions.starts[{i}]: n = {n} outside [{EXPONENT_MIN}, {EXPONENT_MAX}]")

    @property
    def aniso(self) -> bool:
        """Whether a fixed-structure fit leaves C_x and C_y free."""
        return self.isotropic is not True

    def replace(self, **changes) -> "FitOptions":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-safe dict of every option (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["starts"] = [[list(map(float, c)), float(n)] for c, n in self.starts]
        d["dtype"] = str(np.dtype(self.dtype))
        return d

    def fingerprint(self) -> str:
        """A hash of the options that change results (a resumed run must match)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

"""Batched Levenberg–Marquardt over all texels of a tile at once (numpy).

The same separable problem as :mod:`btfkit.fitting.problem`: for a
lobe shape x the albedos (ρ_d, α) of each channel are the exact bounded
least-squares solution, and only x is iterated.  Every texel of a tile moves
at once: the lobe values, Jacobians and normal equations are stacked arrays
and one ``np.linalg.solve`` call takes every texel's step.

Step (Levenberg 1944, Marquardt 1963): (JᵀJ + λ·diag(JᵀJ)) δ = −Jᵀr, taken
when it lowers the texel's cost (λ /= 3) and refused otherwise (λ *= 4; the
normal equations of a refused step are reused).  J is Kaufman's
approximation of the Jacobian of the variable-projection residual, the lobe
derivative projected off the span of the free linear columns (Kaufman, "A
variable projection method for solving separable nonlinear least squares
problems", BIT 15, 1975); it keeps the step from fighting the re-solved
albedos.  With G = √w·a·∂S/∂x and Q = √w·[a, a·S] the free columns,
JᵀJ = Σ_c α_c² (GᵀG − GᵀQ (QᵀQ)⁻¹ QᵀG) and Jᵀr = −Σ_c α_c (Gᵀr_c −
GᵀQ (QᵀQ)⁻¹ Qᵀr_c): one product [G Q]ᵀ[G Q yt] per texel gives every term
([G Q]ᵀr_c is [G Q]ᵀyt_c − ρ_c [G Q]ᵀa − α_c [G Q]ᵀ(a S); with weights per
channel the product is [G Q]ᵀ[G Q r]), so the long direction axis is
reduced once per step, and the normal equations of an accepted trial
point are formed from its own cost evaluation.  Steps are clipped to
the bounds of ``problem.bounds`` (a projected LM) and the first lobe is
renormalised to max|C| = 1 after every step, which does not change the cost.

Reduced problems (when the tile has more directions than
``fast_directions`` + ``fast_highlight_directions``):

1. the starts are screened and a first LM pass runs on a stratified subset
   of exact samples (:func:`samples.stratified_directions`, weighted so
   that its cost estimates the cost over all directions; the near-mirror
   bins are taken whole, so a narrow lobe's peak is seen as it is);
2. a second pass refines each texel on the ``fast_highlight_directions``
   directions where its fitted lobes are largest, one by one, plus one
   pseudo-sample per direction group for all the others
   (:class:`GroupSums`).  A group is a cell of p = ω_i ⊙ ω_r, through
   which alone a lobe depends on the direction; its pseudo-sample has
   at = √Σat², yt = Σat·yt/at and p the at²-weighted mean, so its cost is
   the group's cost exactly where the lobe column is constant over the
   group, and every value counts (a subset would leave out most of them:
   a broad lobe, determined by all samples alike, then lands several
   standard errors off);
3. the exact gradient Jᵀr on every direction (one pass, no normal matrix)
   and the second pass's JᵀJ predict the cost decrease of a Gauss–Newton
   step; only texels where it exceeds one noise variance (the step would
   move them by more than about one standard error: a lobe that varies
   over a group by more than the noise) take up to
   ``fast_refine_iterations`` LM steps on every direction.

ρ, the rmse and the cost are then computed on all directions.  The cube
reader sorts a tile's sample columns by group (``samples.cube_tile_samples``)
so that each group's sums are contiguous segments.
Warm starts: every texel begins at the best, by cost, of the options'
starts (or of given candidates); a second pass then offers each texel its
four neighbours' solutions, so a texel stuck in a poor basin takes the
shape its neighbours found (materials are piecewise smooth).

The package: :mod:`.lm` the LM core (:class:`Batch`, :func:`lm`),
:mod:`.reduced` the batches the passes run on (every direction, the
stratified subset, the grouped pseudo-samples), :mod:`.passes` the sequence
of passes (:func:`fit_lobes_batched`).
"""

from ..problem import nnls2_batched
from .lm import Batch, expand_lobes, lm, n_obs, normalise, predicted_decrease, reduce_lobes
from .passes import (
    POLISH_ITERATIONS,
    AlbedoSolution,
    BatchedFit,
    candidates,
    eligible,
    fit_lobes_batched,
    fit_setup,
    n_direction_groups,
    neighbour_candidates,
    polish,
    screen,
    solve_albedos,
)
from .reduced import (
    BLOCK,
    GroupSums,
    albedo_bound,
    gathered_batch,
    highlight_directions,
    refine_on_highlights,
    strata_weights,
    take_columns,
    take_rows,
    texel_batch,
    texel_weights,
)

__all__ = [
    "AlbedoSolution", "BLOCK", "Batch", "BatchedFit", "GroupSums", "POLISH_ITERATIONS", "albedo_bound", "candidates",
    "eligible", "expand_lobes", "fit_lobes_batched", "fit_setup", "gathered_batch", "highlight_directions", "lm",
    "n_direction_groups", "n_obs", "neighbour_candidates", "nnls2_batched", "normalise", "polish",
    "predicted_decrease", "reduce_lobes", "refine_on_highlights", "screen", "solve_albedos", "strata_weights",
    "take_columns", "take_rows", "texel_batch", "texel_weights",
]

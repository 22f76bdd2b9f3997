"""The projected least-squares problem of one texel: Lafortune lobes fitted
to BTF samples by variable projection.

For a fixed lobe shape (C, n) the model value of sample d, channel c is
linear in the two albedos of that channel,

    m_dc = ρ_d,c · a_d + ρ_s,c · a_d · L_d,    L_d = Σ_j max(0, b_dj)^n_j,

with a_d = max(0, cos θ_i) when the cube includes cos θ_i and 1 otherwise.
The weighted least-squares problem min Σ w_dc (y_dc − m_dc)² therefore
separates (Golub & Pereyra, "The differentiation of pseudo-inverses and
nonlinear least squares problems whose variables separate", SIAM J. Numer.
Anal. 10, 1973): ρ is solved exactly by a 2-unknown bounded least squares
per channel, and nlopt optimises only the lobe shape.

The specular unknown is the lobe albedo α = ρ_s·2π/(n₁ + 2), the fraction
of light a Phong-like lobe reflects at normal incidence (Lafortune &
Willems, "Using the modified Phong reflectance model for physically based
rendering", KU Leuven CW 197, 1994; the simulator's materials use the same
normalisation), bounded by 0 ≤ α ≤ ``max_lobe_albedo``.  Without that bound
a sparse dome admits lobes that peak between the samples, are ~10⁻¹⁰⁰ at
every sample and carry ρ_s ~ 10¹⁰⁰.  Because the box 0 ≤ ρ_d, 0 ≤ α ≤ α_max
does not depend on the lobe shape, the gradient of the projected objective
is the partial derivative at the optimal (ρ_d, α) (Danskin's theorem), so
the analytic lobe derivatives give it directly.

Nonlinear variables, per lobe: three coefficients and log n, with log n in
[log EXPONENT_MIN, log EXPONENT_MAX].  The first lobe's coefficients u are
used as C = u / max_k |u_k| (the normalisation of ``reflectance.lafortune``):
for one lobe the projected objective is invariant under u → k·u (ρ_s absorbs
kⁿ), so it is a smooth function of u and the normalisation only keeps lobe
values ≤ 1.  Further lobes use C directly in [−1, 1]³.

Several starts are screened by one objective evaluation each and the best
``n_refine`` are refined locally: a dome samples sharp lobes sparsely, so
the objective has several basins along n.  Where the exact NNLS sets ρ_s = 0
in every channel the objective does not depend on the lobe shape at all (a
flat region without gradient); such starts have the diffuse-only cost and
rank last in the screening.

:func:`lafortune_fit.fit_texel` fits one texel with :func:`fit_prepared`;
the tile solvers (:mod:`.batched`, :mod:`.clustered`, :mod:`.modes`) share
the layout, bounds, starts and the bounded albedo solve defined here.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import nlopt
import numpy as np

from ..errors import FitError
from ..reflectance import BASE_MIN, EXPONENT_MAX, EXPONENT_MIN
from .options import GRID_STARTS, FitOptions, FitStatus

__all__ = [
    "COLLINEAR", "LOG_VALUE_MIN", "Layout", "PreparedFit", "TexelProblem", "albedo_factor", "bounds",
    "diffuse_albedo", "fit_prepared", "lobe_dof", "lobe_terms", "n_parameters", "nnls2", "nnls2_batched",
    "placeholder_lobes", "prepare_samples", "rms", "run_local", "screening_starts", "start_vectors", "status_of",
]

_LOG_N_MIN = math.log(EXPONENT_MIN)
_LOG_N_MAX = math.log(EXPONENT_MAX)
#: Bounds of the first lobe's unnormalised coefficients u.  The objective
#: does not depend on |u|, so any bound above 1 reaches every normalised C
#: while starts (max|u| = 1) stay inside the box as the algorithms require.
_U_BOUND = 2.0
#: det of the 2×2 normal equations below this fraction of Saa·Sss means the
#: lobe and diffuse columns are collinear: solve with one of them only.
COLLINEAR = 1e-12


def n_parameters(n_lobes: int, n_channels: int, isotropic: bool = False) -> int:
    """Free parameters of the model: ρ_d, ρ_s per channel and the lobe shapes.

    The first lobe has 2 free coefficients (its scale is ρ_s's) and n; every
    further lobe 3 coefficients and n.  An isotropic lobe (C_x = C_y) has
    one coefficient fewer.  A diffuse model has ρ_d only.
    """
    if n_lobes == 0:
        return n_channels
    return 2 * n_channels + lobe_dof(n_lobes, isotropic)


def lobe_dof(n_lobes: int, isotropic: bool = False) -> int:
    """Free lobe-shape parameters of ``n_lobes`` lobes: the first lobe's
    scale is ρ_s's, so it has one coefficient fewer than the others."""
    if not n_lobes:
        return 0
    per = 3 if isotropic else 4
    return per - 1 + per * (n_lobes - 1)


class Layout:
    """Map between the solver's variables z and the lobe variables x.

    x holds [C_x, C_y, C_z, log n] per lobe (the first lobe's C as the
    unnormalised u).  Anisotropic lobes use x directly; isotropic ones
    z = [C_xy, C_z, log n] with x = E z, so the gradient is Eᵀ ∂f/∂x.
    """

    def __init__(self, n_lobes: int, isotropic: bool):
        self.n_lobes, self.isotropic = n_lobes, bool(isotropic)
        if self.isotropic:
            e = np.zeros((4, 3))
            e[0, 0] = e[1, 0] = e[2, 1] = e[3, 2] = 1.0
            self.expand_matrix = np.kron(np.eye(n_lobes), e)
        else:
            self.expand_matrix = np.eye(4 * n_lobes)

    def expand(self, z):
        """Lobe variables x = E z of solver variables z."""
        return self.expand_matrix @ z

    def reduce(self, x):
        """z closest to x: C_xy = (C_x + C_y)/2 for isotropic lobes."""
        if not self.isotropic:
            return np.array(x, dtype=np.float64)
        xs = np.asarray(x, dtype=np.float64).reshape(self.n_lobes, 4)
        return np.column_stack([(xs[:, 0] + xs[:, 1]) / 2, xs[:, 2], xs[:, 3]]).ravel()

    def bounds(self):
        """Lower and upper bounds of the solver variables z (see :func:`bounds`)."""
        lo, hi = bounds(self.n_lobes)
        if not self.isotropic:
            return lo, hi
        return self.reduce(lo), self.reduce(hi)


# --- start points --------------------------------------------------------------


def start_vectors(options: FitOptions, n_lobes: int | None = None) -> list[np.ndarray]:
    """Nonlinear start vectors x = [u or C (3), log n] per lobe."""
    n_lobes = options.n_lobes if n_lobes is None else n_lobes
    guesses = [(np.asarray(c, dtype=np.float64), float(n)) for c, n in options.starts]
    rng = np.random.default_rng(options.seed)
    for _ in range(options.random_starts):
        c = rng.uniform(-1.0, 1.0, 3)
        n = math.exp(rng.uniform(_LOG_N_MIN, _LOG_N_MAX))
        guesses.append((c, n))
    out = []
    for i in range(len(guesses)):
        x = []
        for j in range(n_lobes):
            c, n = guesses[(i + j) % len(guesses)]
            c = c / np.max(np.abs(c))
            if j > 0:
                c = 0.9 * c
            x.extend([*c, math.log(n)])
        out.append(np.array(x))
    return out


def screening_starts(options: FitOptions, n_lobes: int) -> list[np.ndarray]:
    """Start vectors the tile modes screen: the options' starts and, for one
    lobe, ``GRID_STARTS`` too (for more lobes their combinations are too many)."""
    if n_lobes == 1:
        options = options.replace(starts=tuple(options.starts) + GRID_STARTS)
    return start_vectors(options, n_lobes)


def bounds(n_lobes: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (4K,) of the lobe variables x: the first
    lobe's u in [−``_U_BOUND``, ``_U_BOUND``]³, further lobes' C in
    [−1, 1]³, log n in [log EXPONENT_MIN, log EXPONENT_MAX]."""
    lo, hi = [], []
    for j in range(n_lobes):
        cb = _U_BOUND if j == 0 else 1.0
        lo.extend([-cb] * 3 + [_LOG_N_MIN])
        hi.extend([cb] * 3 + [_LOG_N_MAX])
    return np.array(lo), np.array(hi)


# --- the projected problem of one texel ----------------------------------------


def nnls2(s_aa, s_as, s_ss, s_ay, s_sy, s_max=math.inf):
    """argmin of q(d, s) = (d, s) S (d, s)ᵀ − 2 (d, s)·t over d ≥ 0, 0 ≤ s ≤ s_max.

    S = [[s_aa, s_as], [s_as, s_ss]], t = (s_ay, s_sy): the weighted normal
    equations of y ≈ d·a + s·a·L for one channel.  q is a convex quadratic
    on a box: its minimum is the unconstrained one when that is feasible,
    else the best of the minima on the edges s = 0, d = 0 and s = s_max,
    each a clipped one-variable solution.  Plain floats: for a few channels
    this is several times cheaper than numpy on arrays of length C.
    """
    det = s_aa * s_ss - s_as * s_as
    if det > COLLINEAR * s_aa * s_ss:
        rd = (s_ss * s_ay - s_as * s_sy) / det
        rs = (s_aa * s_sy - s_as * s_ay) / det
        if rd >= 0.0 and 0.0 <= rs <= s_max:
            return rd, rs
    best = (0.0, 0.0)
    best_q = 0.0
    edges = [
        (max(s_ay, 0.0) / s_aa if s_aa > 0.0 else 0.0, 0.0),
        (0.0, min(max(s_sy, 0.0) / s_ss, s_max) if s_ss > 0.0 else 0.0),
    ]
    if s_max < math.inf:
        edges.append((max(s_ay - s_max * s_as, 0.0) / s_aa if s_aa > 0.0 else 0.0, s_max))
    for d, s_ in edges:
        q = d * (d * s_aa + 2.0 * s_ * s_as - 2.0 * s_ay) + s_ * (s_ * s_ss - 2.0 * s_sy)
        if q < best_q:
            best, best_q = (d, s_), q
    return best


def nnls2_batched(s_aa, s_as, s_ss, s_ay, s_sy, s_max):
    """Vectorised :func:`nnls2`: argmin over d ≥ 0, 0 ≤ s ≤ s_max
    of the convex quadratic with normal matrix [[s_aa, s_as], [s_as, s_ss]]
    and right side (s_ay, s_sy); all arguments broadcast (s_max may be inf).
    The minimum of a convex quadratic on a box is the unconstrained one when
    feasible, else the best of the clipped one-variable minima on the edges."""
    s_aa, s_as, s_ss, s_ay, s_sy = np.broadcast_arrays(s_aa, s_as, s_ss, s_ay, s_sy)
    det = s_aa * s_ss - s_as * s_as
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ok = det > COLLINEAR * s_aa * s_ss
        rd = s_ss * s_ay
        rd -= s_as * s_sy
        rd /= det
        rs = s_aa * s_sy
        rs -= s_as * s_ay
        rs /= det
    s_max = np.broadcast_to(s_max, np.shape(rd))
    feasible = ok & (rd >= 0.0) & (rs >= 0.0) & (rs <= s_max)
    if feasible.all():
        return rd, rs
    # the edges, only where the unconstrained minimum is not feasible
    bad = ~feasible
    s_aa, s_as, s_ss, s_ay, s_sy, s_max = (q[bad] for q in (s_aa, s_as, s_ss, s_ay, s_sy, s_max))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_aa = np.where(s_aa > 0, 1.0 / np.where(s_aa > 0, s_aa, 1.0), 0.0)
        inv_ss = np.where(s_ss > 0, 1.0 / np.where(s_ss > 0, s_ss, 1.0), 0.0)
    finite_max = np.where(np.isfinite(s_max), s_max, 0.0)
    zero = np.zeros_like(s_aa)
    with np.errstate(invalid="ignore", over="ignore"):  # an infinite lobe column (n·log b overflowed): NaN, never taken
        cands = [
            (np.maximum(s_ay, 0.0) * inv_aa, zero),
            (zero, np.minimum(np.maximum(s_sy, 0.0) * inv_ss, s_max)),
            (np.maximum(s_ay - finite_max * s_as, 0.0) * inv_aa, finite_max),
        ]
    best_d, best_s = np.zeros_like(s_aa), np.zeros_like(s_aa)
    best_q = np.zeros_like(s_aa)
    for d, s in cands:
        with np.errstate(invalid="ignore", over="ignore"):
            q = d * (d * s_aa + 2.0 * s * s_as - 2.0 * s_ay) + s * (s * s_ss - 2.0 * s_sy)
        better = q < best_q  # False where q is NaN: such a candidate is never taken
        best_d, best_s, best_q = np.where(better, d, best_d), np.where(better, s, best_s), np.where(better, q, best_q)
    rd, rs = np.array(rd), np.array(rs)  # arrays also where the arguments were scalars
    rd[bad], rs[bad] = best_d, best_s
    return rd, rs


class TexelProblem:
    """The projected least-squares problem of one texel's valid samples.

    y (D, C) values scaled to rms 1; w (D, C) weights scaled to mean 1;
    a (D,) cos θ_i or 1; p (D, 3) the products ω_i,k ω_r,k, formed once;
    albedo_max the bound of α in the units of y.  The lobe column is
    S_d = g(n₁)·Σ_j v_dj with g(n) = (n + 2)/(2π), so that its coefficient is
    the lobe albedo α and ρ_s = α·g(n₁).
    Everything that does not depend on the lobe shape is precomputed so an
    evaluation costs a few numpy calls on arrays of length D.
    """

    def __init__(self, y, w, a, p, n_lobes, albedo_max=math.inf):
        self.y, self.w, self.a, self.p = y, w, a, p
        self.n_lobes = n_lobes
        self.albedo_max = albedo_max
        self.pt = np.ascontiguousarray(p.T)
        self.a_col = a[:, None]
        self.minus_2a = -2.0 * a
        wa2 = w * (a * a)[:, None]
        way = w * a[:, None] * y
        self.wa2_t = np.ascontiguousarray(wa2.T)
        # one product with L gives Σ w a² L and Σ w a y L for every channel
        self.stat_t = np.ascontiguousarray(np.hstack([wa2, way]).T)
        self.s_aa = wa2.sum(axis=0).tolist()
        self.s_ay = way.sum(axis=0).tolist()
        self.s_yy = np.einsum("dc,dc->c", w * y, y)
        self.uniform = bool(np.all(w == 1.0))  # then Σ w r² needs no product with w
        self.a_s = np.empty((len(a), 2))
        self.a_s[:, 0] = a
        self.n_ch = y.shape[1]
        self.n_evals = 0
        self.best_f = math.inf
        self.best_x = None

    def lobes(self, x):
        """(C (K, 3), n (K,), m, k) at x: C with the first lobe normalised,
        m = |u_k| the largest magnitude of the first lobe's u."""
        xs = x.reshape(self.n_lobes, 4)
        c = xs[:, :3].copy()
        mags = [abs(u) for u in c[0].tolist()]
        k = mags.index(max(mags))
        m = max(mags[k], 1e-12)
        c[0] /= m
        return c, np.exp(xs[:, 3]), m, k

    def lobe_terms(self, c, n):
        """Lobe values v (K, D), log b and max(b, BASE_MIN).

        The rules of ``reflectance.lafortune.lobe_value``: exactly zero where
        b ≤ BASE_MIN, the power as exp(n·log b).  Multiplying by the mask
        (rather than np.where) keeps the zero exact since exp(…) is finite.
        """
        return lobe_terms(c, n, self.pt)

    def albedos(self, column):
        """Per-channel bounded (ρ_d, α) for the lobe column S (D,)."""
        nc = self.n_ch
        st = (self.stat_t @ column).tolist()
        s_ss = (self.wa2_t @ (column * column)).tolist()
        rd, al = [], []
        for ch in range(nc):
            d, s_ = nnls2(self.s_aa[ch], st[ch], s_ss[ch], self.s_ay[ch], st[nc + ch], self.albedo_max)
            rd.append(d)
            al.append(s_)
        return np.array(rd), np.array(al)

    def residual(self, column, rho_d, albedo):
        """y − a·ρ_d − a·S·α (D, C), as one product [a, a·S] @ [ρ_d; α]."""
        self.a_s[:, 1] = self.a * column
        m = self.a_s @ np.vstack([rho_d, albedo])
        return np.subtract(self.y, m, out=m)

    def screen(self, starts) -> np.ndarray:
        """Objective values (S,) of start vectors (S, 4K), no gradient, in
        one vectorised pass over the directions; counted as S evaluations.

        For ranking only: the cost comes from the normal equations,
        Σ_c [Σwy² − 2ρ_d Σway − 2α Σway·S + ρ_d² Σwa² + 2ρ_d α Σwa²S +
        α² Σwa²S²], which loses the digits of a near-exact fit to
        cancellation but orders the starts as the residual would.
        """
        xs = np.asarray(starts, dtype=np.float64).reshape(len(starts), self.n_lobes, 4)
        self.n_evals += len(xs)
        c = xs[..., :3].copy()
        c[:, 0] /= np.maximum(np.max(np.abs(c[:, 0]), axis=-1), 1e-12)[:, None]
        n = np.exp(xs[..., 3])
        v, _, _ = lobe_terms(c, n, self.pt)  # (S, K, D)
        col = v.sum(axis=1) * ((n[:, 0] + 2.0) / (2.0 * math.pi))[:, None]
        nc = self.n_ch
        st = col @ self.stat_t.T  # (S, 2C): Σ w a² S, Σ w a y S
        s_ss = (col * col) @ self.wa2_t.T
        s_aa, s_ay = np.array(self.s_aa), np.array(self.s_ay)
        rd, al = nnls2_batched(s_aa, st[:, :nc], s_ss, s_ay, st[:, nc:], self.albedo_max)
        with np.errstate(over="ignore", invalid="ignore"):
            f = self.s_yy - 2.0 * (rd * s_ay + al * st[:, nc:]) + rd * rd * s_aa + 2.0 * rd * al * st[:, :nc] \
                + al * al * s_ss
            f = np.maximum(f.sum(axis=1), 0.0)
        return np.where(np.isfinite(f), f, 1e300)

    def solve(self, x):
        """(C, n, ρ_d, ρ_s, residual) at nonlinear variables x."""
        c, n, _, _ = self.lobes(x)
        v, _, _ = self.lobe_terms(c, n)
        g = albedo_factor(n[0])
        column = v.sum(axis=0) * g
        rho_d, albedo = self.albedos(column)
        return c, n, rho_d, albedo * g, self.residual(column, rho_d, albedo)

    def objective(self, x, grad):
        """Σ w r² at the optimal ρ; its gradient goes into ``grad`` if sized."""
        self.n_evals += 1
        c, n, m, k = self.lobes(x)
        v, logb, bm = self.lobe_terms(c, n)
        lobe_sum = v[0] if self.n_lobes == 1 else v.sum(axis=0)
        g = albedo_factor(n[0])
        column = lobe_sum * g
        rho_d, albedo = self.albedos(column)
        r = self.residual(column, rho_d, albedo)
        w_r = r if self.uniform else self.w * r
        # einsum, not vdot: OpenBLAS threads dot products longer than 10⁴, and
        # waking threads for every evaluation costs more than the product
        f = float(np.einsum("dc,dc->", w_r, r))
        if grad.size > 0:
            # dF/dS_d = −2 a_d Σ_c w r α: (ρ_d, α) held at their optimum (Danskin).
            g_s = self.minus_2a * (w_r @ albedo)
            # dv/db = n·v/b and dv/dn = v·log b (both 0 where v = 0).  They
            # are finite: v/b = b^(n−1) ≤ BASE_MIN^(−1/2) for n ≥ 1/2.
            out = np.empty((self.n_lobes, 4))
            out[:, :3] = g * ((v * (n[:, None] / bm) * g_s) @ self.p)
            out[:, 3] = g * ((v * logb) @ g_s) * n
            # S = g(n₁)·L: dg/d log n₁ = n₁/(2π)
            out[0, 3] += n[0] / (2.0 * math.pi) * float(lobe_sum @ g_s)
            # C₁ = u/m with m = |u_k|: dC₁/du = (I − C₁ e_kᵀ sgn u_k)/m
            g0 = out[0, :3]
            radial = float(np.dot(c[0], g0))
            g0 /= m
            g0[k] -= radial / m * math.copysign(1.0, x[k])
            grad[:] = out.ravel()
        if not math.isfinite(f):
            f = 1e300
        if f < self.best_f:
            self.best_f, self.best_x = f, x.copy()
        return f


#: Lobe values below exp(LOG_VALUE_MIN) ≈ 1e−304 are flushed to zero (a
#: change of less than 1e−304): numpy's vectorised exp takes a slow path,
#: about ten times slower, for arguments whose result is subnormal or
#: underflows, which every sample with b ≤ BASE_MIN would otherwise be.
LOG_VALUE_MIN = -700.0


def lobe_terms(c, n, pt):
    """Lobe values v (…, K, D), log max(b, BASE_MIN) and max(b, BASE_MIN) of
    lobes C (…, K, 3), n (…, K) at the products p transposed (…, 3, D).

    The rules of ``reflectance.lafortune.lobe_value``: exactly zero where
    b ≤ BASE_MIN (the mask multiplies a finite exp), the power as
    exp(n·log b); values below exp(``LOG_VALUE_MIN``) are flushed to zero.
    """
    b = c @ pt
    bm = np.maximum(b, BASE_MIN)
    logb = np.log(bm)
    arg = n[..., None] * logb
    keep = (b > BASE_MIN) & (arg > LOG_VALUE_MIN)
    np.maximum(arg, LOG_VALUE_MIN, out=arg)
    v = np.exp(arg, out=arg)
    v *= keep
    return v, logb, bm


def albedo_factor(n1) -> float:
    """g(n) = (n + 2)/(2π): ρ_s = α·g(n₁) for a lobe albedo α."""
    return (float(n1) + 2.0) / (2.0 * math.pi)


def run_local(problem: TexelProblem, x0, options: FitOptions, layout: Layout | None = None) -> int:
    """One nlopt run from x0 (lobe variables); returns the nlopt result code."""
    layout = layout or Layout(problem.n_lobes, False)
    z0 = layout.reduce(x0)
    dim = z0.size
    opt = nlopt.opt(getattr(nlopt, options.algorithm), dim)
    lo, hi = layout.bounds()
    opt.set_lower_bounds(lo)
    opt.set_upper_bounds(hi)
    e = layout.expand_matrix
    if layout.isotropic:
        gx = np.zeros(e.shape[0])

        def objective(z, grad):
            if grad.size > 0:
                f = problem.objective(e @ z, gx)
                grad[:] = gx @ e
                return f
            return problem.objective(e @ z, grad)
    else:
        objective = problem.objective
    opt.set_min_objective(objective)
    opt.set_maxeval(options.max_evals)
    opt.set_xtol_rel(options.xtol_rel)
    opt.set_xtol_abs(options.xtol_rel)
    # Near a noisy minimum f ≈ σ²·N, and a relative change xtol² of f is a
    # parameter step of about xtol·√N standard deviations: negligible.  On
    # noise-free data f → 0 and this never stops the run early.
    opt.set_ftol_rel(options.xtol_rel**2)
    # failures (round-off, …) come back as result codes; the best point seen
    # is kept by the problem whatever the code
    opt.set_exceptions_enabled(False)
    nlopt.srand(options.seed)  # only stochastic algorithms draw from it
    opt.optimize(np.clip(z0, lo, hi))
    return int(opt.last_optimize_result())


def status_of(code: int) -> FitStatus:
    """The :class:`FitStatus` of an nlopt result code."""
    if code == nlopt.MAXEVAL_REACHED:
        return FitStatus.MAX_EVALS
    if code > 0:
        return FitStatus.CONVERGED
    return FitStatus.STOPPED


# --- one texel's fit --------------------------------------------------------------


def placeholder_lobes(options: FitOptions, n_lobes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lobe shape reported when ρ_s = 0: the first start's (no information)."""
    k = options.n_lobes if n_lobes is None else n_lobes
    if k == 0:
        return np.zeros((0, 3)), np.zeros(0)
    x = start_vectors(options, k)[0].reshape(k, 4)
    return x[:, :3].copy(), np.exp(x[:, 3])


def prepare_samples(values, wi, wr, valid, weights, cos_included):
    """Valid samples of one texel as float64: values y (D', C), weights
    w (D', C), a = cos θ_i or 1 (D',), and the products ω_i·ω_r (D', 3)."""
    y = np.asarray(values, dtype=np.float64)
    wi = np.asarray(wi, dtype=np.float64)
    wr = np.asarray(wr, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] < 1:
        raise FitError(f"values: expected shape (D, C), got {y.shape}")
    d, n_ch = y.shape
    for name, arr in (("wi", wi), ("wr", wr)):
        if arr.shape != (d, 3):
            raise FitError(f"{name}: expected shape ({d}, 3), got {arr.shape}")
    ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(wi), axis=1) & np.all(np.isfinite(wr), axis=1)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != (d,):
            raise FitError(f"valid: expected shape ({d},), got {valid.shape}")
        ok &= valid.astype(bool)
    if weights is None:
        w = np.ones((d, n_ch))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape == (d,):
            w = w[:, None]
        if w.shape not in ((d, 1), (d, n_ch)):
            raise FitError(f"weights: expected shape ({d},) or ({d}, {n_ch}), got {w.shape}")
        w = np.broadcast_to(w, (d, n_ch))
        # a non-finite, negative or zero weight excludes the sample
        ok &= np.all(np.isfinite(w) & (w > 0), axis=1)
    y, w, wi, wr = y[ok], w[ok], wi[ok], wr[ok]
    a = np.maximum(wi[:, 2], 0.0) if cos_included else np.ones(len(y))
    return y, w, a, wi * wr


def rms(a) -> float:
    """Root mean square, formed on a/max|a| so that squares cannot overflow."""
    peak = float(np.max(np.abs(a))) if a.size else 0.0
    if peak == 0.0:
        return 0.0
    return peak * float(np.sqrt(np.mean((a / peak) ** 2)))


def diffuse_albedo(y, w, a):
    """NNLS for ρ_d alone per channel: Σ w a y / Σ w a², clipped at 0."""
    s_aa = (w * (a * a)[:, None]).sum(axis=0)
    s_ay = (w * a[:, None] * y).sum(axis=0)
    ok = (s_aa > 0) & (s_ay > 0)
    return np.where(ok, s_ay / np.where(ok, s_aa, 1.0), 0.0)


class PreparedFit(NamedTuple):
    """One texel's fit in float64: parameters, errors and the lobe variables.

    cost: Σ w (y − m)² with the weights scaled to mean 1 and the values to
    weighted rms 1 (scale-free: what model selection compares; the number
    of samples where the model is 0); x: the lobe variables
    [u or C (3), log n] per lobe, a warm start for a richer model.
    """

    rho_d: np.ndarray
    rho_s: np.ndarray
    lobe_c: np.ndarray
    lobe_n: np.ndarray
    rmse: float
    cost: float
    n_evals: int
    status: FitStatus
    x: np.ndarray


def fit_prepared(y, w, a, p, n_channels, options: FitOptions, *, n_lobes=None, isotropic=None,
                  x_starts=None, n_refine=None) -> PreparedFit:
    """Fit one texel's valid samples (see :func:`fit_texel`).

    n_lobes, isotropic: the structure (default: the options'); x_starts:
    start vectors screened instead of the options' starts; n_refine: local
    runs from the best screened starts (default: the options').
    """
    k = options.n_lobes if n_lobes is None else n_lobes
    iso = (not options.aniso) if isotropic is None else bool(isotropic)
    c_none, n_none = placeholder_lobes(options, k)
    x_none = np.column_stack([c_none, np.log(n_none)]).ravel() if k else np.zeros(0)
    zeros = np.zeros(n_channels)
    if len(y) == 0:
        return PreparedFit(zeros, zeros, c_none, n_none, 0.0, 0.0, 0, FitStatus.NO_DATA, x_none)
    if not np.any(y > 0):
        cost = float(y.size) if np.any(y < 0) else 0.0
        return PreparedFit(zeros, zeros, c_none, n_none, rms(y), cost, 0, FitStatus.BLACK, x_none)
    # Values to rms 1 and weights to mean 1: the objective is then O(1) for
    # a dark and a bright texel alike, so the tolerances mean the same.
    # Dividing by the largest first keeps the squares in range.
    w = w / np.max(w)
    w = w / np.mean(w)
    scale = rms(y * np.sqrt(w))
    y = y / scale
    if k == 0 or len(y) < 2 + lobe_dof(k, iso):
        rho_d = diffuse_albedo(y, w, a)
        r = y - a[:, None] * rho_d
        return PreparedFit(rho_d * scale, zeros, c_none, n_none, scale * rms(r),
                           float(np.sum(w * r * r)), 0, FitStatus.DIFFUSE_ONLY, x_none)

    albedo_max = math.inf if options.max_lobe_albedo is None else options.max_lobe_albedo / scale
    problem = TexelProblem(y, w, a, p, k, albedo_max)
    layout = Layout(k, iso)
    starts = start_vectors(options, k) if x_starts is None else list(x_starts)
    # an isotropic fit screens the starts as it will run them: C_x = C_y
    starts = [layout.expand(layout.reduce(x0)) for x0 in starts]
    order = np.argsort(problem.screen(starts), kind="stable")
    screened = [starts[i] for i in order]
    best_code, best_f = nlopt.FAILURE, math.inf
    for x0 in screened[: options.n_refine if n_refine is None else n_refine]:
        code = run_local(problem, x0, options, layout)
        # the status reported is that of the run that found the best point
        if problem.best_f < best_f:
            best_f, best_code = problem.best_f, code
    x = problem.best_x
    c, n, rho_d, rho_s, r = problem.solve(x)
    return PreparedFit(rho_d * scale, rho_s * scale, c, n, scale * rms(r),
                       float(np.einsum("dc,dc->", w * r, r)), problem.n_evals, status_of(best_code), x.copy())

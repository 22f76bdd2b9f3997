"""Lafortune lobes as used for spatially varying BRDFs (McAllister et al. 2002).

For light direction ω_i and view direction ω_r in the sample frame (unit
vectors pointing away from the surface), the model BRDF is

    f_r(ω_i, ω_r) = ρ_d + ρ_s · Σ_j max(0, b_j)^n_j,
    b_j = C_x,j ω_r,x ω_i,x + C_y,j ω_r,y ω_i,y + C_z,j ω_r,z ω_i,z

(Lafortune et al., "Non-linear approximation of reflectance functions",
SIGGRAPH 1997; McAllister, Lastra, Heidrich, "Efficient rendering of
spatial bi-directional reflectance distribution functions", Graphics
Hardware 2002).  ρ_d and ρ_s are per colour channel; C and n per lobe are
shared by the channels.

Numerical rules (the same in the shaders):

* a base b ≤ BASE_MIN contributes exactly zero (no NaN from a negative base
  raised to a fractional power);
* the power is taken in the log domain, exp(n·log b), so huge exponents do
  not overflow and tiny bases underflow gracefully to zero;
* n is clamped to [EXPONENT_MIN, EXPONENT_MAX].

Identifiability: scaling C_j by k scales lobe j by kⁿ, which ρ_s could absorb
for one lobe.  We fix the scale of the *first* lobe: max_k |C_k,1| = 1, so its
peak value is ≤ 1 and ρ_s is its amplitude.  Further lobes keep a free scale
with |C_k,j| ≤ 1; their amplitude relative to the first is |C_j|^n_j.
:func:`normalise_first_lobe` maps any parameters to this form.

The BTF value the cube stores is f_r·cos θ_i when the cube's metadata says
``cos_included`` (the physical measurement), else f_r; :func:`btf_value`
applies that convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constants import BASE_MIN, EXPONENT_MAX, EXPONENT_MIN

__all__ = [
    "LafortuneParams",
    "lobe_base",
    "lobe_value",
    "lobe_value_and_grad",
    "brdf",
    "btf_value",
    "normalise_first_lobe",
]


@dataclass
class LafortuneParams:
    """Per-texel model parameters; leading axes ``...`` index texels.

    rho_d: (..., C) diffuse; rho_s: (..., C) specular albedo;
    lobe_c: (..., K, 3) lobe coefficients (C_x, C_y, C_z); lobe_n: (..., K).
    K = 0 is a purely diffuse model.
    """

    rho_d: np.ndarray
    rho_s: np.ndarray
    lobe_c: np.ndarray
    lobe_n: np.ndarray

    @property
    def n_lobes(self) -> int:
        return int(np.shape(self.lobe_n)[-1])

    def astype(self, dtype) -> "LafortuneParams":
        return LafortuneParams(
            *(np.asarray(a, dtype=dtype) for a in (self.rho_d, self.rho_s, self.lobe_c, self.lobe_n))
        )

    def __getitem__(self, index) -> "LafortuneParams":
        return LafortuneParams(
            self.rho_d[index], self.rho_s[index], self.lobe_c[index], self.lobe_n[index]
        )


def lobe_base(c, wi, wr):
    """b = Σ_k C_k ω_r,k ω_i,k; ``c`` (..., 3), ``wi``/``wr`` (..., 3)."""
    c = np.asarray(c)
    return np.sum(c * np.asarray(wi) * np.asarray(wr), axis=-1)


def _clamped_exponent(n):
    return np.clip(n, EXPONENT_MIN, EXPONENT_MAX)


def _working_dtype(*arrays):
    """The float dtype lobes are evaluated and returned in: at least float32.

    float16 cannot hold the intermediates n·log b (n up to 1e4) nor the
    derivative n·b^(n−1), which is ≈ n near a sharp lobe's peak and grows
    past float16's maximum (65504) as soon as rounded directions make b
    slightly exceed 1; float32 is also what the shaders compute in.
    """
    out = np.result_type(*arrays)
    if not np.issubdtype(out, np.floating):
        out = np.dtype(np.float64)
    return np.promote_types(out, np.float32)


def lobe_value(c, n, wi, wr):
    """max(0, b)^n evaluated as exp(n·log b), zero where b ≤ BASE_MIN.

    float64 for float64 inputs, else float32 (see ``_working_dtype``).
    """
    c, wi, wr = np.asarray(c), np.asarray(wi), np.asarray(wr)
    work = _working_dtype(c, wi, wr)
    b = lobe_base(c.astype(work, copy=False), wi.astype(work, copy=False), wr.astype(work, copy=False))
    n = _clamped_exponent(np.asarray(n, dtype=work))
    positive = b > BASE_MIN
    logb = np.log(np.where(positive, b, 1.0))
    return np.where(positive, np.exp(n * logb), 0.0)


def lobe_value_and_grad(c, n, wi, wr):
    """Lobe value and its gradient with respect to C (..., 3) and n (...).

    d/dC_k = n·b^(n−1)·ω_r,k ω_i,k,  d/dn = bⁿ·log b; both zero where
    b ≤ BASE_MIN (the value is identically zero there).  b^(n−1) is formed
    as value/b, before multiplying by n, so it never overflows where the
    value and the derivative are finite.  Where n is clamped the derivative
    with respect to n is zero.  float64 for float64 inputs, else float32.
    """
    c, wi, wr = np.asarray(c), np.asarray(wi), np.asarray(wr)
    work = _working_dtype(c, wi, wr)
    wi = wi.astype(work, copy=False)
    wr = wr.astype(work, copy=False)
    b = lobe_base(c.astype(work, copy=False), wi, wr)
    n_raw = np.asarray(n, dtype=np.promote_types(work, np.asarray(n).dtype))
    n_cl = _clamped_exponent(n_raw).astype(work, copy=False)
    positive = b > BASE_MIN
    bs = np.where(positive, b, 1.0)
    logb = np.log(bs)
    value = np.where(positive, np.exp(n_cl * logb), 0.0)
    dvalue_db = np.where(positive, n_cl * (value / bs), 0.0)
    d_c = dvalue_db[..., None] * (wi * wr)
    inside = (n_raw >= EXPONENT_MIN) & (n_raw <= EXPONENT_MAX)
    d_n = np.where(positive & inside, value * logb, 0.0)
    return value, d_c, d_n


def _lobe_sum(params: LafortuneParams, wi, wr):
    """Σ_j lobe_j for texel params broadcast against directions.

    params arrays have texel shape T = params.rho_d.shape[:-1]; wi/wr must
    broadcast against T + (3,) after inserting direction axes by the caller.
    """
    K = params.n_lobes
    wi = np.asarray(wi)
    out = None
    for j in range(K):
        v = lobe_value(params.lobe_c[..., j, :], params.lobe_n[..., j], wi, wr)
        out = v if out is None else out + v
    if out is None:
        shape = np.broadcast_shapes(np.shape(wi)[:-1], np.shape(wr)[:-1], np.shape(params.rho_d)[:-1])
        out = np.zeros(shape, dtype=np.result_type(wi, params.rho_d))
    return out


def brdf(params: LafortuneParams, wi, wr):
    """f_r (..., C) for texel params and directions that broadcast.

    Typical use: params with texel shape (T,) expanded to (T, 1) by the
    caller and directions (T, D, 3) or (D, 3).
    """
    s = _lobe_sum(params, wi, wr)
    return params.rho_d + params.rho_s * s[..., None]


def btf_value(params: LafortuneParams, wi, wr, cos_included: bool = True):
    """The cube's value: f_r·max(0, cos θ_i) if ``cos_included``, else f_r."""
    f = brdf(params, wi, wr)
    if cos_included:
        cos_i = np.maximum(np.asarray(wi)[..., 2], 0.0)
        f = f * cos_i[..., None]
    return f


def normalise_first_lobe(params: LafortuneParams) -> LafortuneParams:
    """Rescale so the first lobe has max|C| = 1, ρ_s absorbing m^n.

    Texels whose first lobe is all zero are left unchanged.  Where m^n would
    overflow it is computed in the log domain and clipped to the float range.
    """
    if params.n_lobes == 0:
        return params
    c = np.array(params.lobe_c, dtype=np.float64, copy=True)
    n = _clamped_exponent(np.asarray(params.lobe_n, dtype=np.float64))
    m = np.max(np.abs(c[..., 0, :]), axis=-1)
    ok = m > 0
    m_safe = np.where(ok, m, 1.0)
    c[..., 0, :] /= m_safe[..., None]
    # ρ_s becomes ρ_s·m^n1; lobes j > 1 keep their absolute value, so their
    # C_j is scaled by m^(−n1/n_j) to make up for the new ρ_s.
    log_scale = n[..., 0] * np.log(m_safe)  # log m^n
    rho_s = np.asarray(params.rho_s, dtype=np.float64) * np.exp(np.clip(log_scale, -700, 700))[..., None]
    for j in range(1, params.n_lobes):
        k = np.exp(-log_scale / n[..., j])
        c[..., j, :] *= k[..., None]
    return LafortuneParams(
        np.asarray(params.rho_d, dtype=np.float64), rho_s, c, np.asarray(params.lobe_n, dtype=np.float64)
    )

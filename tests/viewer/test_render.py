"""The GL renderer against the CPU model of btfkit.reflectance.

The shaders get the parameters in float16 and the directions in float32, so
every comparison is made against ``btf_value`` in float64 on exactly those
rounded inputs; what is left is float32 shader arithmetic, bounded per texel
by :func:`shader_error_bound` from the precision the GLSL 4.50 specification
(§4.7.1, "Range and Precision") grants each operation.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from btfkit.errors import BtfkitError, DataError
from btfkit.geometry import SampleGrid, spherical_to_vector
from btfkit.reflectance import LafortuneParams, btf_value, constants
from btfkit.reflectance.constants import BASE_MIN, EXPONENT_MAX, EXPONENT_MIN, MAX_LOBES
from btfkit.viewer import render
from btfkit.viewer.gl import create_context
from btfkit.viewer.render import evaluate_texels_gl, plane_camera, render_plane, save_png

U = 2.0**-24  # float32 unit roundoff: a correctly rounded + or × errs by ≤ U relative
ULP = 2.0**-23  # ulp(x) ≤ ULP·|x| for a normal float32 x
FLT_MIN = float(np.finfo(np.float32).tiny)  # GPUs may flush anything below to zero
SHADERS = Path(render.__file__).parent / "shaders"


def gamma(k: int) -> float:
    """γ_k = kU/(1 − kU): relative error bound of k chained roundings
    (Higham, Accuracy and Stability of Numerical Algorithms, §3.1)."""
    return k * U / (1 - k * U)


@pytest.fixture(scope="module")
def ctx():
    context = create_context()
    yield context
    context.release()


# --- the error bound ---------------------------------------------------------


def _lobe64(b, n):
    """max(0, b)^n with the model's rules, in float64."""
    positive = b > BASE_MIN
    log_b = np.log(np.where(positive, b, 1.0))
    return np.where(positive, np.exp(np.clip(n, EXPONENT_MIN, EXPONENT_MAX) * log_b), 0.0)


def _lobe_bound(c, n, wi, wr):
    """(error bound, upper value) of one lobe computed in float32 GLSL.

    * b = Σ C_k ω_r,k ω_i,k: each term passes ≤ 4 roundings (2 products, 2
      sums) whatever the order or fusing, so |δb| ≤ γ_4 Σ|C_k ω_r,k ω_i,k|.
      The lobe is monotone in b, so its value lies between the values at
      b ∓ δb — this also covers bases that change sign or cross BASE_MIN.
    * log2 errs by < 2^-21 absolute in [0.5, 2] and 3 ulp outside, the
      product x = n·log2 b by U|x| more, exp2(x) by (3 + 2|x|) ulp relative.
    * Results below FLT_MIN may be flushed to zero.
    """
    t = c * wr * wi
    b = t.sum(-1)
    db = gamma(4) * np.abs(t).sum(-1)
    v = _lobe64(b, n)
    v_lo, v_hi = _lobe64(b - db, n), _lobe64(b + db, n)
    n_c = np.clip(n, EXPONENT_MIN, EXPONENT_MAX)
    lo = np.maximum(b - db, BASE_MIN)
    hi = np.maximum(b + db, BASE_MIN)
    log_mag = np.maximum(np.abs(np.log2(lo)), np.abs(np.log2(hi)))
    x_mag = n_c * log_mag
    dx = n_c * (2.0**-21 + 3 * ULP * log_mag) + U * x_mag
    with np.errstate(over="ignore", invalid="ignore"):
        rel = np.expm1(dx * np.log(2.0) + (3 + 2 * x_mag) * ULP)
        e_log = np.where(v_hi > 0, v_hi * rel, 0.0)
    err = np.maximum(v_hi - v, v - v_lo) + e_log + FLT_MIN
    return err, v_hi + e_log


def shader_error_bound(p: LafortuneParams, wi, wr, cos_included=True):
    """Per texel and channel bound on |GL − btf_value| for float64 inputs
    that are exactly the shader's (float16 parameters, float32 directions).

    The lobe errors scale with ρ_s; then K − 1 lobe sums, ρ_s·Σ, ρ_d + ·
    and × cos θ_i are K + 2 roundings of non-negative terms, each ≤ U of the
    largest value F_hi the result can take.
    """
    k = p.n_lobes
    err = np.zeros(wi.shape[:-1])
    top = np.zeros(wi.shape[:-1])
    for j in range(k):
        e, v = _lobe_bound(p.lobe_c[..., j, :], p.lobe_n[..., j], wi, wr)
        err, top = err + e, top + v
    f_hi = p.rho_d + p.rho_s * top[..., None]
    bound = p.rho_s * err[..., None] + gamma(k + 2) * f_hi + FLT_MIN
    if cos_included:
        bound = bound * np.maximum(wi[..., 2], 0.0)[..., None] + FLT_MIN
    return bound


# --- random parameter maps at the extremes -----------------------------------


def _tiny_base_view(c, wi, target):
    """A unit ω_r above the horizon with Σ C_k ω_i,k ω_r,k = target."""
    d = c * wi
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    norm = np.where(norm > 0, norm, 1.0)  # callers keep only |C∘ω_i| > 1e-3
    dh = d / norm
    e = np.array([0.0, 0.0, 1.0]) - dh[..., 2:3] * dh
    e /= np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-300)
    s = np.clip(target[..., None] / norm, -1.0, 1.0)
    return s * dh + np.sqrt(1 - s**2) * e


def random_case(seed: int, k: int, rows: int = 24, cols: int = 32):
    """Parameters rounded to float16 and directions rounded to float32 (as
    float64 arrays): exponents log-uniform on [0.5, 1e4] with the bounds
    themselves and clamped values mixed in, light directions up to 89° plus
    a few below the horizon, views in the mirror direction, random, or
    placed so the first lobe's base is within ±1e-3..0 of zero."""
    rng = np.random.default_rng(seed)
    shape = (rows, cols)
    rho_d = rng.uniform(0.0, 1.0, shape + (3,))
    rho_s = 10.0 ** rng.uniform(-3, 3, shape + (3,))
    c = rng.uniform(-1.0, 1.0, shape + (k, 3))
    mirror = rng.random(shape + (k,)) < 0.5  # lobes peaking near the mirror direction
    c[mirror] = np.array([-1.0, -1.0, 1.0]) * rng.uniform(0.6, 1.0, (mirror.sum(), 1))
    if k:
        c[..., 0, :] /= np.max(np.abs(c[..., 0, :]), axis=-1, keepdims=True)  # first lobe: max|C| = 1
    n = 10.0 ** rng.uniform(np.log10(0.5), 4.0, shape + (k,))
    special = rng.random(shape + (k,))
    n[special < 0.05] = 0.5
    n[(special >= 0.05) & (special < 0.1)] = 1.0e4
    n[(special >= 0.1) & (special < 0.13)] = 0.1  # clamped up to 0.5
    n[(special >= 0.13) & (special < 0.16)] = 3.0e4  # clamped down to 1e4
    if k:
        c[..., 0, :][special[..., 0] < 0.02] = 0.0  # a zero lobe: b = 0 exactly
    params = LafortuneParams(rho_d, rho_s, c, n).astype(np.float16).astype(np.float64)

    theta_i = rng.uniform(0.0, np.deg2rad(89.0), shape)
    theta_i.flat[:: 7] = np.deg2rad(89.0)
    theta_i.flat[3:: 29] = np.deg2rad(90.5)  # below the horizon: cos θ_i clamps to 0
    wi = spherical_to_vector(theta_i, rng.uniform(0, 2 * np.pi, shape)).astype(np.float32).astype(np.float64)
    mirror_wr = wi * np.array([-1.0, -1.0, 1.0])
    jitter = rng.normal(0.0, 0.02, shape + (3,))
    wr_mirror = mirror_wr + jitter
    wr_mirror /= np.linalg.norm(wr_mirror, axis=-1, keepdims=True)
    wr_random = spherical_to_vector(rng.uniform(0, np.deg2rad(89.0), shape), rng.uniform(0, 2 * np.pi, shape))
    kind = rng.integers(0, 3, shape)
    wr = np.where((kind == 0)[..., None], wr_mirror, wr_random)
    if k:
        targets = np.array([1e-3, 1e-5, 1e-7, 1e-9, 0.0, -1e-9, -1e-7, -1e-5, -1e-3])
        target = rng.choice(targets, shape)
        c0 = params.lobe_c[..., 0, :]
        usable = (kind == 2) & (np.linalg.norm(c0 * wi, axis=-1) > 1e-3)
        wr = np.where(usable[..., None], _tiny_base_view(c0, wi, target), wr)
    wr = wr.astype(np.float32).astype(np.float64)
    return params, wi, wr


@pytest.mark.parametrize("k", range(MAX_LOBES + 1))
def test_gl_matches_cpu_model_within_float32_bound(ctx, k):
    params, wi, wr = random_case(seed=100 + k, k=k)
    gl = evaluate_texels_gl(params, wi, wr, ctx=ctx)
    ref = btf_value(params, wi, wr)
    bound = shader_error_bound(params, wi, wr)
    assert gl.dtype == np.float32 and gl.shape == ref.shape
    assert np.isfinite(gl).all()
    excess = np.abs(gl - ref) / bound
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= 1.0, (
        f"texel {worst[:2]}: GL {gl[worst]!r}, CPU {ref[worst]!r}, bound {bound[worst]!r}"
    )
    # Below the horizon the value is exactly zero, not merely small.
    below = wi[..., 2] < 0
    assert below.any() and np.all(gl[below] == 0.0)
    if k:
        # The comparison must bite: many texels carry a lobe-dominated value
        # whose bound is far tighter than the value itself.
        lobe_part = ref - params.rho_d * np.maximum(wi[..., 2:3], 0.0)
        strong = lobe_part[..., 0] > 0.5 * ref[..., 0]
        assert strong.mean() > 0.1
        assert np.median(bound[strong][:, 0] / ref[strong][:, 0]) < 1e-4


def test_gl_without_cosine(ctx):
    params, wi, wr = random_case(seed=7, k=2, rows=8, cols=16)
    gl = evaluate_texels_gl(params, wi, wr, cos_included=False, ctx=ctx)
    ref = btf_value(params, wi, wr, cos_included=False)
    bound = shader_error_bound(params, wi, wr, cos_included=False)
    assert np.isfinite(gl).all()
    assert np.all(np.abs(gl - ref) <= bound)
    below = wi[..., 2] < 0
    assert below.any() and np.all(gl[below] > 0)  # f_r itself does not vanish there


def test_invalid_parameter_maps_are_rejected(ctx):
    params, wi, wr = random_case(seed=3, k=1, rows=2, cols=3)
    bad = LafortuneParams(params.rho_d, params.rho_s.copy(), params.lobe_c, params.lobe_n)
    bad.rho_s[1, 2, 0] = 1.0e5  # beyond float16
    with pytest.raises(DataError, match=r"rho_s\[1, 2, 0\]"):
        evaluate_texels_gl(bad, wi, wr, ctx=ctx)
    bad.rho_s[1, 2, 0] = np.nan
    with pytest.raises(DataError, match=r"rho_s\[1, 2, 0\]"):
        evaluate_texels_gl(bad, wi, wr, ctx=ctx)
    wi_nan = wi.copy()
    wi_nan[0, 1, 2] = np.inf
    with pytest.raises(DataError, match=r"wi\[0, 1, 2\]"):
        evaluate_texels_gl(params, wi_nan, wr, ctx=ctx)
    four = LafortuneParams(params.rho_d, params.rho_s, np.zeros((2, 3, 4, 3)), np.ones((2, 3, 4)))
    with pytest.raises(DataError, match="at most 3"):
        evaluate_texels_gl(four, wi, wr, ctx=ctx)


# --- the constants come from btfkit.reflectance.constants --------------------

_NUMBER = re.compile(r"(?<![\w.])(\d+\.\d*|\.\d+|\d+)([eE][+-]?\d+)?(?![\w.])")


def test_shader_files_hold_no_model_constants():
    files = sorted(p for p in SHADERS.iterdir() if p.suffix in {".glsl", ".vert", ".frag"})
    expected = {"lafortune.glsl", "material.glsl", "mesh.vert", "mesh.frag", "texels.vert", "texels.frag"}
    assert {p.name for p in files} >= expected
    forbidden = {EXPONENT_MIN, EXPONENT_MAX, BASE_MIN, float(MAX_LOBES)}
    for p in files:
        text = p.read_text()
        code = re.sub(r"//[^\n]*", "", text)  # comments may name the values
        literals = {float(m.group(0)) for m in _NUMBER.finditer(code)}
        assert not literals & forbidden, f"{p.name} hard-codes {literals & forbidden}"
        assert "#define LAF_" not in text
    model = (SHADERS / "lafortune.glsl").read_text()
    for name in ("LAF_EXPONENT_MIN", "LAF_EXPONENT_MAX", "LAF_BASE_MIN", "LAF_MAX_LOBES"):
        assert name in model
    for name in ("texels.frag", "mesh.frag", "texels.vert", "mesh.vert"):
        lines = render.shader_source(name).split("\n")
        assert lines[0].startswith("#version")
        assert "\n".join(lines[1:5]) == constants.glsl_defines()


def test_shaders_follow_changed_constants(ctx, monkeypatch):
    """Compiling after the constants change must change the shader's clamps;
    with the shipped values each texel below would differ by far more than
    the float32 tolerance."""
    monkeypatch.setattr(constants, "EXPONENT_MIN", 2.0)
    monkeypatch.setattr(constants, "EXPONENT_MAX", 100.0)
    monkeypatch.setattr(constants, "BASE_MIN", 0.25)
    c_z = np.array([0.9, 0.9, 0.2])
    n = np.array([1000.0, 0.5, 3.0])
    params = LafortuneParams(
        np.zeros((1, 3, 3)), np.ones((1, 3, 3)),
        np.stack([np.zeros(3), np.zeros(3), c_z], axis=-1)[None, :, None, :], n[None, :, None],
    ).astype(np.float16).astype(np.float64)
    up = np.tile([0.0, 0.0, 1.0], (1, 3, 1))
    gl = evaluate_texels_gl(params, up, up, cos_included=False, ctx=ctx)[0, :, 0]
    b = params.lobe_c[0, :, 0, 2]
    expected = np.array([b[0] ** 100.0, b[1] ** 2.0, 0.0])
    # float32: n·log2 errs by ≤ 100·2^-21 ≈ 5e-5 relative, exp2 by a few ulp.
    np.testing.assert_allclose(gl, expected, rtol=1e-4, atol=0)
    shipped = np.array([b[0] ** 1000.0, b[1] ** 0.5, b[2] ** 3.0])
    assert np.all(np.abs(shipped - expected) > 1e-3 * np.maximum(expected, 1e-3))


# --- the plane -----------------------------------------------------------------


def _constant_params(rows, cols, rho_d, rho_s=(0.0, 0.0, 0.0), c=None, n=None):
    k = 0 if c is None else 1
    return LafortuneParams(
        np.broadcast_to(np.asarray(rho_d, float), (rows, cols, 3)).copy(),
        np.broadcast_to(np.asarray(rho_s, float), (rows, cols, 3)).copy(),
        np.broadcast_to(np.asarray(c if k else [], float).reshape(k, 3), (rows, cols, k, 3)).copy(),
        np.full((rows, cols, k), float(n or 1.0)),
    ).astype(np.float16).astype(np.float64)


def _signed_distance_to_sample(camera, rows, cols, pitch):
    """Pixel-centre distance (px) to the projected sample outline, > 0 inside."""
    hx, hy = cols * pitch / 2, rows * pitch / 2
    corners = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]])
    outline = camera.project(corners).astype(np.float32).reshape(-1, 1, 2)
    v, u = np.mgrid[: camera.height, : camera.width]
    return np.array(
        [cv2.pointPolygonTest(outline, (float(x), float(y)), True) for x, y in zip(u.ravel(), v.ravel())]
    ).reshape(camera.height, camera.width)


def test_diffuse_plane_under_normal_light(ctx):
    rows, cols, pitch = 20, 30, 1e-3
    params = _constant_params(rows, cols, rho_d=(0.2, 0.5, 0.8))
    irradiance = np.array([2.0, 1.0, 0.5])
    kw = dict(view_theta=np.deg2rad(40), view_phi=np.deg2rad(30), size=(64, 48))
    image = render_plane(params, pitch, light_theta=0.0, light_phi=0.0, light_irradiance=irradiance,
                         exposure=1.5, ctx=ctx, **kw)
    assert image.shape == (48, 64, 3) and image.dtype == np.float32
    camera = plane_camera(rows, cols, pitch, **kw)
    dist = _signed_distance_to_sample(camera, rows, cols, pitch)
    inside, outside = dist >= 1.0, dist <= -1.0
    assert inside.sum() > 300 and outside.sum() > 300
    expected = params.rho_d[0, 0] * irradiance * 1.5
    # Bilinear filtering of four equal texels (≤ 7 roundings), × cos θ_i = 1,
    # × E, × exposure: γ_10 relative.
    np.testing.assert_allclose(
        image[inside], np.broadcast_to(expected, image[inside].shape), rtol=gamma(10), atol=0
    )
    assert np.all(image[outside] == 0.0)


def test_glossy_highlight_in_mirror_direction_is_at_image_centre(ctx):
    rows, cols, pitch, n = 16, 16, 1e-3, 1000.0
    params = _constant_params(rows, cols, rho_d=(0, 0, 0), rho_s=(1, 1, 1), c=(-1, -1, 1), n=n)
    theta = np.deg2rad(30)
    size = (65, 49)  # odd: the sample centre projects onto a pixel centre
    image = render_plane(params, pitch, view_theta=theta, view_phi=np.pi, light_theta=theta, light_phi=0.0,
                         size=size, ctx=ctx)
    lum = image.sum(-1)
    row, col = np.unravel_index(np.argmax(lum), lum.shape)
    assert abs(row - (size[1] - 1) / 2) <= 1 and abs(col - (size[0] - 1) / 2) <= 1
    # At the centre pixel ω_r is the mirror direction, b = 1: the value is
    # cos θ_i.  b is stationary there, so only its own rounding (γ_4) and the
    # log2 error (2^-21 absolute) count, each times n: ≤ 1e3·(2.4e-7 + 4.8e-7).
    np.testing.assert_allclose(image[(size[1] - 1) // 2, (size[0] - 1) // 2], np.cos(theta), rtol=1e-3)
    # A highlight, not a glow: the lobe falls off steeply away from the centre.
    assert np.median(lum[lum > 0]) < 0.1 * lum.max()


@pytest.mark.parametrize("tiles", [1, 2])
def test_texel_orientation_matches_sample_frame(ctx, tiles):
    rows, cols, pitch = 8, 12, 1e-3
    params = _constant_params(rows, cols, rho_d=(0.1, 0.1, 0.1))
    params.rho_d[1, 2] = 1.0  # one bright texel, off every symmetry axis
    kw = dict(view_theta=np.deg2rad(35), view_phi=np.deg2rad(200), size=(96 * tiles, 72 * tiles), tiles=tiles)
    image = render_plane(params, pitch, light_theta=0.0, light_phi=0.0, linear_filter=False, ctx=ctx, **kw)
    camera = plane_camera(rows, cols, pitch, **kw)
    x, y = SampleGrid(rows, cols, pitch).texel_to_xy(1, 2)
    # Copy (a, b) of the map is shifted by (a, b)·size from the tiled plane's corner.
    shifts = (np.arange(tiles) - (tiles - 1) / 2)
    centres = np.array([[x + a * cols * pitch, y + b * rows * pitch, 0.0] for a in shifts for b in shifts])
    predicted = camera.project(centres)
    count, _, stats, blobs = cv2.connectedComponentsWithStats((image[..., 0] > 0.5).astype(np.uint8))
    blobs, area = blobs[1:], stats[1:, cv2.CC_STAT_AREA]  # label 0 is the dim rest
    assert count - 1 == tiles**2 and np.all(area >= 9)  # a texel spans several pixels here
    # The centroid of a projected square lies within a fraction of a pixel of
    # its projected centre (perspective over one texel is nearly affine).
    gap = np.linalg.norm(predicted[:, None, :] - blobs[None, :, :], axis=-1)
    assert np.all(gap.min(axis=1) <= 1.0)


def test_render_plane_rejects_view_from_below(ctx):
    params = _constant_params(2, 2, rho_d=(0.5, 0.5, 0.5))
    with pytest.raises(BtfkitError, match="view_theta"):
        render_plane(params, 1e-3, view_theta=np.deg2rad(100), view_phi=0, light_theta=0, light_phi=0,
                     ctx=ctx)


# --- PNG --------------------------------------------------------------------------


def _srgb_codes(linear):
    """8-bit codes of the sRGB encoding (IEC 61966-2-1:1999, eq. for V')."""
    x = np.clip(linear, 0.0, 1.0)
    v = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.rint(v * 255).astype(np.uint8)


def test_save_png_encodes_srgb(tmp_path):
    values = np.array([0.0, 0.001, 0.0031308, 0.05, 0.18, 0.5, 0.9, 1.0, 4.0, np.inf, -1.0, 0.02])
    linear = np.stack([values, values[::-1], np.roll(values, 3)], axis=-1).reshape(3, 4, 3)
    path = tmp_path / "out.png"
    save_png(path, linear, exposure=0.5)
    read = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert read.dtype == np.uint8 and read.shape == (3, 4, 3)
    np.testing.assert_array_equal(read[..., ::-1], _srgb_codes(linear * 0.5))
    assert [p.name for p in tmp_path.iterdir()] == ["out.png"]
    import os

    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # the mode open() gives, not a temporary file's 0600


def test_save_png_leaves_existing_file_on_error(tmp_path):
    path = tmp_path / "out.png"
    save_png(path, np.full((2, 2, 3), 0.18))
    before = path.read_bytes()
    bad = np.full((2, 2, 3), 0.18)
    bad[1, 0, 2] = np.nan
    with pytest.raises(DataError, match=r"\(1, 0\) channel 2"):
        save_png(path, bad)
    with pytest.raises(DataError, match="shape"):
        save_png(path, np.zeros((2, 2)))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["out.png"]


# --- context creation ---------------------------------------------------------------


def test_missing_gl_names_system_packages():
    """With no EGL vendor and no X display, neither backend can work."""
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["__EGL_VENDOR_LIBRARY_FILENAMES"] = "/nonexistent/egl_vendor.json"
    code = (
        "from btfkit.viewer.gl import create_context\n"
        "from btfkit.errors import BtfkitError\n"
        "try:\n    create_context()\nexcept BtfkitError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for pkg in ("libegl1", "libgl1", "libegl-mesa0", "libgl1-mesa-dri"):
        assert pkg in out.stdout

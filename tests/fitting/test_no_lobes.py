"""n_lobes = 0: a purely diffuse model (ρ_d per channel), optionally with the
residual basis, on every mode and selection path.

A diffuse-only texel is a linear non-negative least-squares problem, one
unknown per channel: the fit must be its exact optimum (checked against
``scipy.optimize.nnls``), and with a residual the error must be the
truncated SVD's of the diffuse residual (Eckart–Young).
"""

import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import nnls

from btfkit.fitting import FitOptions, FitStatus, fit_cube
from btfkit.fitting.driver import _read_samples
from btfkit.fitting.modes import fit_tile_samples
from btfkit.geometry import bonn81
from btfkit.store.cube import write_cube
from btfkit.store.fit import read_fit

R, C = 4, 6
BLACK, EMPTY = (1, 2), (2, 4)  # a texel with one black channel (G), a texel with every sample masked


def _write(path, rows, cols, tile, masked, seed, gloss=0.0):
    """Diffuse values with noise; ``gloss``: plus a sheen no diffuse model
    holds (a mirror lobe of per-texel strength), for the residual to take."""
    d = bonn81().vectors[::6]  # 14 views × 14 lights
    n = len(d)
    rng = np.random.default_rng(seed)
    rho = rng.uniform(0.05, 0.8, (rows, cols, 3))
    cos = np.maximum(d[:, 2], 0.0)
    values = cos[None, :, None, None, None] * rho[None, None]  # (V, L, R, C, 3)
    if gloss:
        cos_m = np.outer(d[:, 2], d[:, 2]) - d[:, :2] @ d[:, :2].T  # ω_r mirrored about the normal · ω_i, (V, L)
        mirror = np.maximum(cos_m, 0.0) ** 8 * cos[None, :]
        strength = rng.uniform(0.0, gloss, (rows, cols, 3))
        values = values + mirror[:, :, None, None, None] * strength[None, None]
    values = np.broadcast_to(values, (n, n, rows, cols, 3)) + rng.normal(0.0, 0.02, (n, n, rows, cols, 3))
    mask = np.zeros(values.shape[:4], np.uint8)
    if masked:
        values[..., BLACK[0], BLACK[1], 1] = -np.abs(values[..., BLACK[0], BLACK[1], 1])  # no positive value: ρ = 0
        mask[rng.random(mask.shape) < 0.15] = 1
        mask[..., EMPTY[0], EMPTY[1]] = 4
    vd = np.ascontiguousarray(np.broadcast_to(d.astype(np.float32)[:, None, None], (len(d), rows, cols, 3)))
    attrs = {"working_space": "sRGB", "cos_included": True, "pitch_m": 1e-4, "source": "test"}
    return write_cube(path, values.astype(np.float32), mask, vd, vd, attrs, tile=tile)


@pytest.fixture(scope="module")
def masked_cube(tmp_path_factory):
    """4×6 texels in 2 tiles, 15% of the samples masked, one black channel, one empty texel."""
    return _write(tmp_path_factory.mktemp("nl") / "masked.zarr", R, C, 4, True, 3)


@pytest.fixture(scope="module")
def full_cube(tmp_path_factory):
    """4×4 texels in one tile, nothing masked: the residual's sketch is exact."""
    return _write(tmp_path_factory.mktemp("nl") / "full.zarr", 4, 4, 8, False, 4, gloss=0.5)


def _cube_arrays(cube):
    """values (R, C, D, 3) float64, valid (R, C, D), a = max(0, cos θ_i) (R, C, D), view-major."""
    v = np.asarray(cube.data[...], np.float64)
    V, L, rows, cols, ch = v.shape
    values = np.moveaxis(v, (2, 3), (0, 1)).reshape(rows, cols, V * L, ch)
    valid = np.moveaxis(np.asarray(cube.mask[...]) == 0, (2, 3), (0, 1)).reshape(rows, cols, V * L)
    cos = np.maximum(np.asarray(cube.light_dirs, np.float64)[..., 2], 0.0)  # (L, R, C)
    a = np.broadcast_to(np.moveaxis(cos, 0, 2)[:, :, None, :], (rows, cols, V, L)).reshape(rows, cols, V * L)
    return values, valid, a


def _nnls_rho_d(cube):
    """Per texel and channel the NNLS optimum of y ≈ ρ_d·a over the valid samples."""
    values, valid, a = _cube_arrays(cube)
    rows, cols, _, ch = values.shape
    out = np.zeros((rows, cols, ch))
    for r in range(rows):
        for c in range(cols):
            ok = valid[r, c]
            if ok.any():
                for k in range(ch):
                    out[r, c, k] = nnls(a[r, c, ok][:, None], values[r, c, ok, k])[0][0]
    return out


@pytest.fixture(scope="module")
def reference(masked_cube):
    return _nnls_rho_d(masked_cube)


def _check_diffuse(rho_d, n_lobes, lobe_c, lobe_n, ref, rows, cols, rtol=1e-12):
    """No lobe arrays, n_lobes 0, ρ_d = the NNLS optimum ``ref`` (hence ≥ 0)."""
    assert lobe_c.shape == (rows, cols, 0, 3) and lobe_n.shape == (rows, cols, 0)
    np.testing.assert_array_equal(n_lobes, 0)
    np.testing.assert_allclose(rho_d, ref, rtol=rtol, atol=rtol * np.abs(ref).max())
    assert np.all(rho_d >= 0)


OPTION_SETS = [
    {"mode": "fast"},
    {"mode": "balanced"},
    {"mode": "accurate"},
    {"mode": "fast", "clusters": 2},
    {"mode": "fast", "select": "bic", "isotropic": None},
    {"mode": "balanced", "select": "bic"},
    {"mode": "accurate", "select": "tolerance", "tolerance": 0.05, "isotropic": True},
]


@pytest.mark.parametrize("extra", OPTION_SETS, ids=lambda e: "-".join(f"{k}={v}" for k, v in e.items()))
def test_tile_fit_is_the_nnls_optimum(masked_cube, reference, extra):
    """The tile solvers, without the store: ρ_d equals NNLS's, ρ_s = 0, the
    black channel and the empty texel are exactly 0, statuses as documented."""
    opts = FitOptions(n_lobes=0, **extra)
    for r0, r1, c0, c1 in masked_cube.tiles():
        fit = fit_tile_samples(_read_samples(masked_cube, (r0, r1, c0, c1), opts), opts)
        tr, tc = r1 - r0, c1 - c0
        p = fit.params
        _check_diffuse(p.rho_d.reshape(tr, tc, 3), fit.n_lobes, p.lobe_c.reshape(tr, tc, 0, 3),
                       p.lobe_n.reshape(tr, tc, 0), reference[r0:r1, c0:c1], tr, tc)
        np.testing.assert_array_equal(p.rho_s, 0.0)
        assert np.all(fit.n_evals == 0)  # solved directly: no iterative solver ran
        status = fit.status.reshape(tr, tc)
        for (r, c) in np.ndindex(tr, tc):
            want = FitStatus.NO_DATA if (r0 + r, c0 + c) == EMPTY else FitStatus.DIFFUSE_ONLY
            assert status[r, c] == want
    assert reference[BLACK][1] == 0.0 and reference[EMPTY].tolist() == [0.0, 0.0, 0.0]


# --- whole cubes through fit_cube and the store ----------------------------------------------


#: every mode × residual rank 0, 2, auto; the other paths with a chosen rank
CUBE_CASES = [(e, r) for e in OPTION_SETS[:3] for r in (0, 2, None)] + [(e, None) for e in OPTION_SETS[3:]]


@pytest.mark.parametrize("extra, rank", CUBE_CASES, ids=lambda v: (
    f"rank={'auto' if v is None else v}" if not isinstance(v, dict) else "-".join(f"{k}={x}" for k, x in v.items())))
def test_fit_cube_writes_a_readable_diffuse_fit(masked_cube, reference, tmp_path, extra, rank):
    opts = FitOptions(n_lobes=0, residual_rank=rank, residual_max_rank=3, **extra)
    res = fit_cube(masked_cube, tmp_path / "fit", opts, workers=1, report=False)
    back = read_fit(tmp_path / "fit")
    for f, rtol in ((res, 1e-12), (back, 1e-6)):  # the store holds float32
        _check_diffuse(f.params.rho_d, f.maps["n_lobes"], f.params.lobe_c, f.params.lobe_n,
                       reference, R, C, rtol)
        status = np.full((R, C), FitStatus.DIFFUSE_ONLY)
        status[EMPTY] = FitStatus.NO_DATA
        np.testing.assert_array_equal(f.maps["status"], status)
    assert back.attrs["n_lobes"] == 0
    assert back.residual_rank == res.residual_rank
    assert res.residual_rank == rank if rank is not None else 0 <= res.residual_rank <= 3


@pytest.mark.parametrize("mode, rank", [("fast", 1), ("fast", 2), ("fast", None), ("balanced", 2), ("accurate", None)],
                         ids=lambda v: f"rank={'auto' if v is None else v}" if not isinstance(v, str) else v)
def test_residual_is_the_truncated_svd_of_the_diffuse_residual(full_cube, tmp_path, mode, rank):
    """Unmasked cube: error and s·H are those of the rank-k truncated SVD of
    R = y − a·ρ_d (Eckart–Young), ρ_d NNLS's."""
    res = fit_cube(full_cube, tmp_path / "fit", FitOptions(n_lobes=0, mode=mode, residual_rank=rank), workers=1,
                   report=False)
    values, valid, a = _cube_arrays(full_cube)
    assert valid.all()
    rows, cols, d, ch = values.shape
    rho = _nnls_rho_d(full_cube)
    np.testing.assert_allclose(res.params.rho_d, rho, rtol=1e-12)
    r = values - a[..., None] * rho[:, :, None, :]  # (R, C, D, ch)
    rm = np.moveaxis(r, 3, 2).reshape(rows * cols * ch, d)  # rows (texel, channel), as residual.residual_matrix
    u, sv, vt = np.linalg.svd(rm, full_matrices=False)
    k = res.residual_rank
    assert k == rank if rank is not None else k >= 1
    approx = (u[:, :k] * sv[:k]) @ vt[:k]
    left = (rm - approx).reshape(rows, cols, ch * d)
    want = np.sqrt(np.mean(left * left, axis=2))
    np.testing.assert_allclose(res.rmse, want, rtol=1e-8)
    np.testing.assert_allclose(res.attrs["summary"]["residual_singular_values"][:k], sv[:k], rtol=1e-9)
    sh = np.einsum("rcxk,kd->rcxd", res.residual_s, res.residual_h.reshape(k, d))
    np.testing.assert_allclose(sh.reshape(-1, d), approx, atol=1e-9 * np.abs(rm).max())
    # the fitted total error is the Eckart–Young bound Σ_{i>k} σ_i²
    np.testing.assert_allclose(np.sum(res.rmse**2) * ch * d, np.sum(sv[k:] ** 2), rtol=1e-8)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "btfkit", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("extra", [[], ["--mode", "fast", "--select", "bic", "--residual-rank", "2"]],
                         ids=["default", "fast-bic-rank2"])
def test_cli_fit_with_no_lobes_exits_0(masked_cube, reference, tmp_path, extra):
    out = tmp_path / "fit"
    p = _cli("fit", str(masked_cube.path), "--out", str(out), "--lobes", "0", "--workers", "1", *extra)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    back = read_fit(out)
    _check_diffuse(back.params.rho_d, back.maps["n_lobes"], back.params.lobe_c, back.params.lobe_n, reference, R, C,
                   1e-6)
    assert back.residual_rank == (2 if "2" in extra else 0)
    assert (out / "report.md").exists()

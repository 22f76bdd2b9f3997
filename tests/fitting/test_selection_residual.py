"""Model selection against the true order, and the residual's truncated SVD."""

import numpy as np
import pytest

from btfkit.fitting import FitOptions, fit_tile_samples, tile_samples
from btfkit.fitting import residual as res
from btfkit.fitting.selection import REL_FLOOR, bic, choose_residual_rank, ladder
from btfkit.geometry import bonn81
from btfkit.reflectance import LafortuneParams, btf_value

#: well-separated lobes: mirror, retro-reflective, anisotropic mirror
LOBES = [((-1.0, -1.0, 1.0), 80.0), ((0.85, 0.85, 0.85), 12.0), ((-0.97, -0.6, 0.97), 25.0)]


def bonn_pairs(n_pairs, seed):
    v = bonn81().vectors
    idx = np.random.default_rng(seed).choice(81 * 81, n_pairs, replace=False)
    return v[idx // 81], v[idx % 81]


def texel(k, rng):
    rho_d = rng.uniform(0.1, 0.3) * np.array([1.0, 0.8, 0.6])
    c = np.array([l[0] for l in LOBES[:k]]).reshape(k, 3)
    n = np.array([l[1] for l in LOBES[:k]]) * rng.uniform(0.8, 1.25, k)
    rho_s = (0.5 * (n[0] + 2) / (2 * np.pi) if k else 0.0) * np.ones(3)
    return LafortuneParams(rho_d, rho_s, c, n)


@pytest.mark.parametrize("mode,min_rate", [("balanced", 0.95), ("fast", 0.85)])
def test_bic_picks_the_true_order(mode, min_rate):
    """8 texels each of 0, 1, 2, 3 lobes (lobes 1–2 isotropic, the 3rd not),
    600 Bonn pairs, Gaussian noise of 2% of the texel's rms.  Stated bound:
    the order is right for ≥ 95% of texels with nlopt refinement (balanced)
    and ≥ 85% with the batched solver alone (its 2- and 3-lobe fits have no
    neighbours of the same material here to warm-start from)."""
    wi, wr = bonn_pairs(600, 1)
    rng = np.random.default_rng(1)
    truth = np.repeat(np.arange(4), 8)
    ys = np.array([btf_value(texel(k, rng), wi, wr) for k in truth])
    ys += 0.02 * np.sqrt(np.mean(ys**2, axis=(1, 2)))[:, None, None] * rng.normal(size=ys.shape)
    fit = fit_tile_samples(tile_samples(ys, wi, wr, shape=(4, 8)),
                           FitOptions(mode=mode, select="bic", n_lobes=3, isotropic=None))
    rate = np.mean(fit.n_lobes == truth)
    assert rate >= min_rate, (fit.n_lobes, truth)
    right = fit.n_lobes == truth
    # the chosen model's error is at the noise level (2% ± 3σ of its χ²
    # spread, √(2/N) ≈ 2% relative, so < 2.2%) where the order is right;
    # the batched solver may end a 3-lobe fit in a wrong basin
    at_noise = fit.rel_rmse < 0.022
    assert np.mean(at_noise[right]) >= min_rate
    # isotropy: the 3-lobe texels need the anisotropic lobe
    assert np.mean(~fit.isotropic[(truth == 3) & right]) >= 0.9


def test_tolerance_picks_the_simplest_model_meeting_it():
    wi, wr = bonn_pairs(400, 2)
    rng = np.random.default_rng(2)
    ys = np.array([btf_value(texel(k, rng), wi, wr) for k in (0, 1, 2)])
    fit = fit_tile_samples(tile_samples(ys, wi, wr, shape=(1, 3)),
                           FitOptions(mode="balanced", select="tolerance", tolerance=1e-4, n_lobes=3, isotropic=None))
    # noise-free: the true order is the first to meet 1e-4, and isotropic comes first
    assert fit.n_lobes.tolist() == [0, 1, 2]
    assert np.all(fit.rel_rmse <= 1e-4)
    assert fit.isotropic[1] and fit.isotropic[2]
    loose = fit_tile_samples(tile_samples(ys, wi, wr, shape=(1, 3)),
                             FitOptions(mode="fast", select="tolerance", tolerance=10.0, n_lobes=3))
    assert loose.n_lobes.tolist() == [0, 0, 0]


def test_bic_and_ladder():
    opts = FitOptions(select="bic", n_lobes=2, isotropic=None)
    assert ladder(opts) == [[(0, True)], [(1, True), (1, False)], [(2, True), (2, False)]]
    assert ladder(FitOptions(n_lobes=2, isotropic=True)) == [[(2, True)]]
    # the floor: two exact models differ only by the penalty
    n = 1200
    assert bic(1e-30, n, 9) - bic(1e-25, n, 9) == 0.0
    assert bic(REL_FLOOR**2 * n, n, 10) - bic(REL_FLOOR**2 * n, n, 9) == pytest.approx(np.log(n))


def test_truncated_svd_recovers_a_planted_residual():
    """R = S Hᵀ of rank 2 over 3 tiles: the merged sketches give H's span
    exactly (each tile's rank ≤ the sketch rank), the coefficients are
    recovered from the valid samples only, and the rank chosen by BIC is 2."""
    rng = np.random.default_rng(3)
    d, ch = 50, 3
    h_true = np.linalg.qr(rng.normal(size=(d, 2)))[0].T  # (2, D) orthonormal
    tiles, coefs = [], []
    for _ in range(3):
        s = rng.normal(size=(6, ch, 2))
        tiles.append(np.moveaxis(np.einsum("tck,kd->tcd", s, h_true), 1, 2))  # (T, D, C)
        coefs.append(s)
    sketches = [res.tile_sketch(np.moveaxis(r, 2, 1).reshape(-1, d), 6) for r in tiles]
    sing, h = res.merge_sketches(sketches, 6)
    full = np.concatenate([np.moveaxis(r, 2, 1).reshape(-1, d) for r in tiles])
    np.testing.assert_allclose(sing[:2], np.linalg.svd(full, compute_uv=False)[:2], rtol=1e-12)
    assert sing[2] < 1e-12 * sing[0]
    # span: projecting h_true on the first two rows loses nothing
    np.testing.assert_allclose(np.linalg.norm(h_true @ h[:2].T, axis=1), 1.0, rtol=1e-12)
    rss0 = float(np.sum(full**2))
    rank = choose_residual_rank(FitOptions(residual_rank=None), sing, rss0, full.size, full.shape[0], d,
                                np.sqrt(rss0 / full.size))
    assert rank == 2
    assert choose_residual_rank(FitOptions(residual_rank=1), sing, rss0, full.size, full.shape[0], d, 1.0) == 1
    # coefficients from valid samples only: masked entries hold garbage
    valid = rng.uniform(size=(6, d)) > 0.4
    r = np.where(valid[:, :, None], tiles[0], 1e3)
    rmat = np.moveaxis(r, 2, 1).reshape(-1, d)
    s = res.residual_coefficients(rmat, valid, h[:2], ch)
    np.testing.assert_allclose(res.residual_values(s, h[:2]), tiles[0], atol=1e-10)


def test_model_values_match_btf_value():
    wi, wr = bonn_pairs(100, 4)
    rng = np.random.default_rng(4)
    p = LafortuneParams(rng.uniform(0, 1, (5, 3)), rng.uniform(0, 5, (5, 3)),
                        rng.uniform(-1, 1, (5, 2, 3)), rng.uniform(0.5, 300, (5, 2)))
    ref = btf_value(p[:, None], wi[None], wr[None])
    samples = tile_samples(ref, wi, wr)
    np.testing.assert_allclose(res.model_values(p, samples), ref, rtol=1e-12, atol=1e-300)

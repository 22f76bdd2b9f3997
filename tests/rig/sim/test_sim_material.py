"""The ground-truth material: regions, lobes, smooth texture, interior mask."""

import numpy as np
import pytest

from btfkit.geometry import SampleGrid, spherical_to_vector
from btfkit.reflectance import btf_value, normalise_first_lobe
from btfkit.rig.sim import material as mat
from btfkit.rig.sim.material import REGIONS, default_material, material_region_interior

GRID = SampleGrid(48, 60, 0.5e-3)


def test_shapes_regions_and_normalised_lobe():
    p, regions = default_material(GRID, seed=0)
    assert p.rho_d.shape == p.rho_s.shape == (48, 60, 3)
    assert p.lobe_c.shape == (48, 60, 1, 3) and p.lobe_n.shape == (48, 60, 1)
    assert regions.shape == (48, 60) and set(np.unique(regions)) == set(REGIONS)
    for r in REGIONS:
        assert (regions == r).mean() >= 0.25
    assert np.allclose(np.max(np.abs(p.lobe_c[..., 0, :]), axis=-1), 1.0)
    q = normalise_first_lobe(p)
    assert np.allclose(q.rho_s, p.rho_s) and np.allclose(q.lobe_c, p.lobe_c)
    assert np.all(p.rho_d > 0) and np.all(p.rho_s >= 0)
    assert np.all(np.isfinite(p.rho_d)) and np.all(np.isfinite(p.lobe_n))


def test_region_characters():
    p, regions = default_material(GRID, seed=0)
    n = {REGIONS[r]: p.lobe_n[regions == r, 0] for r in REGIONS}
    c = {REGIONS[r]: p.lobe_c[regions == r, 0] for r in REGIONS}
    assert np.all(n["glossy"] >= 200) and np.all(n["glossy"] <= 500)
    assert np.all((n["anisotropic"] >= 20) & (n["anisotropic"] <= 40))
    assert np.all(n["matte"] <= 5)
    assert np.allclose(c["glossy"], [-1, -1, 1])
    aniso = c["anisotropic"]
    assert np.all(np.abs(np.abs(aniso[:, 0]) - np.abs(aniso[:, 1])) > 0.3)
    # diffuse albedo ρ_d·π of the matte band lies in 0.2–0.5
    assert np.all((p.rho_d[regions == 0] * np.pi > 0.15) & (p.rho_d[regions == 0] * np.pi < 0.6))


def test_glossy_highlight_saturates_where_matte_is_mid_range():
    """At the mirror direction for θ = 45° the glossy BTF exceeds the matte one
    by more than the factor 2 from mid-range to full scale."""
    p, regions = default_material(GRID, seed=0)
    wi = spherical_to_vector(np.pi / 4, 0.0)
    wr = spherical_to_vector(np.pi / 4, np.pi)
    matte = btf_value(p[regions == 0], wi, wr).max()
    glossy = btf_value(p[regions == 1], wi, wr).min()
    assert glossy > 2 * matte


def test_anisotropic_lobe_depends_on_the_plane_of_incidence():
    p, regions = default_material(GRID, seed=0)
    t = p[(regions == 2)][:1]
    f_x = btf_value(t, spherical_to_vector(0.5, 0.0), spherical_to_vector(0.5, np.pi))
    f_y = btf_value(t, spherical_to_vector(0.5, np.pi / 2), spherical_to_vector(0.5, 3 * np.pi / 2))
    assert np.all(f_x > 1.5 * f_y)


def test_texture_is_visible_smooth_and_seeded():
    """ρ_d = base·(1 + a_l·f + a_c·g_c) with fields of period ≥ P_min, so a
    neighbour step is at most base·(a_l + a_c)·2π/P_min."""
    p, regions = default_material(GRID, seed=3)
    bound = (mat._LUMINANCE_DEPTH + mat._CHROMA_DEPTH) * 2 * np.pi / mat._MIN_PERIOD_TEXELS
    for r in REGIONS:
        cols = np.nonzero(regions[0] == r)[0]
        band = p.rho_d[:, cols]
        base = np.asarray(mat._REGION_PARAMS[r]["albedo"]) / np.pi
        rel = band / base
        assert rel.std(axis=(0, 1)).min() > 0.03  # visible
        assert np.abs(np.diff(rel, axis=0)).max() <= bound
        assert np.abs(np.diff(rel, axis=1)).max() <= bound
    again, _ = default_material(GRID, seed=3)
    other, _ = default_material(GRID, seed=4)
    assert np.array_equal(again.rho_d, p.rho_d)
    assert not np.allclose(other.rho_d, p.rho_d)


def brute_force_interior(regions, margin):
    rows, cols = regions.shape
    out = np.zeros_like(regions, dtype=bool)
    for i in range(rows):
        for j in range(cols):
            if margin <= i < rows - margin and margin <= j < cols - margin:
                win = regions[i - margin : i + margin + 1, j - margin : j + margin + 1]
                out[i, j] = np.all(win == regions[i, j])
    return out


@pytest.mark.parametrize("margin", [0, 1, 2])
def test_interior_mask_matches_brute_force(margin):
    rng = np.random.default_rng(margin)
    regions = (rng.random((12, 15)) < 0.2).astype(int)
    regions[:, 10:] = 2
    got = material_region_interior(regions, margin)
    want = brute_force_interior(regions, margin) if margin else np.ones_like(got)
    assert np.array_equal(got, want)


def test_default_regions_have_interior_texels():
    _, regions = default_material(GRID, seed=0)
    inside = material_region_interior(regions, margin=2)
    for r in REGIONS:
        assert inside[regions == r].sum() >= 100
    assert not inside[0].any() and not inside[:, -1].any()


def test_too_narrow_sample_is_refused():
    with pytest.raises(ValueError):
        default_material(SampleGrid(8, 2, 1e-3))

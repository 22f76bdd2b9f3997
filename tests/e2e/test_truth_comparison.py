"""evaluate_against_truth: the demo's comparison with the simulator's ground truth, on arrays alone."""

import numpy as np
import pytest

from btfkit.geometry import SampleGrid, bonn81
from btfkit.pipeline import evaluate_against_truth
from btfkit.reflectance import btf_value
from btfkit.reflectance.materials import REGIONS, default_material, material_region_interior


@pytest.fixture(scope="module")
def scene():
    grid = SampleGrid(9, 12, 1e-4)
    truth, regions = default_material(grid, seed=0)
    dirs = bonn81().vectors[::6]
    per_texel = np.broadcast_to(dirs[:, None, None, :], (len(dirs), grid.rows, grid.cols, 3))
    values = btf_value(truth, per_texel[None], per_texel[:, None], cos_included=True)
    return truth, regions, per_texel, values


def test_exact_fit_of_exact_data_has_no_error(scene):
    truth, regions, dirs, values = scene
    valid = np.ones(values.shape[:4], bool)
    c = evaluate_against_truth(values, valid, dirs, dirs, truth, truth, regions)
    assert c.errors["fit_vs_truth_rel_rmse"] == 0 and c.errors["measured_vs_truth_rel_rmse"] == 0
    assert c.errors["valid_fraction"] == 1.0
    interior = material_region_interior(regions, margin=1)
    assert np.all(c.per_texel[interior] == 0) and np.all(np.isnan(c.per_texel[~interior]))
    assert set(c.parameters) == {REGIONS[r] for r in np.unique(regions[interior])}
    assert all(v["rho_d_rel_rmse"] == 0 and v["n_median_rel_err"] == 0 for v in c.parameters.values())


def test_errors_are_the_ones_put_in(scene):
    """Data 2 % above the truth reads 2 % off; a fit with ρd 10 % high reads 10 % off in ρd; invalid
    samples do not count; the inputs are left as they were."""
    truth, regions, dirs, values = scene
    valid = np.ones(values.shape[:4], bool)
    valid[0] = False  # the first view: masked, and made wildly wrong
    data = values * 1.02
    data[0] *= 100
    before = data.copy()
    fitted = type(truth)(truth.rho_d * 1.1, truth.rho_s, truth.lobe_c, truth.lobe_n)
    c = evaluate_against_truth(data, valid, dirs, dirs, fitted, truth, regions)
    np.testing.assert_array_equal(data, before)
    assert c.errors["measured_vs_truth_rel_rmse"] == pytest.approx(0.02, rel=1e-9)
    assert c.errors["valid_fraction"] == pytest.approx(1 - 1 / values.shape[0])
    assert all(v["rho_d_rel_rmse"] == pytest.approx(0.1, rel=1e-9) for v in c.parameters.values())
    assert all(v["rho_s_rel_rmse"] == 0 for v in c.parameters.values())
    assert 0 < c.errors["fit_vs_truth_rel_rmse"] < 0.1  # the diffuse term is only part of the value

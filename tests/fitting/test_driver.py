"""fit_cube on a cube rendered from the simulator's material: output files,
resume, Dask identical to local, the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from btfkit.fitting import FitOptions, fit_cube
from btfkit.fitting.driver import TILES_DIR
from btfkit.fitting.synthetic import render_cube
from btfkit.geometry import SampleGrid, bonn81
from btfkit.rig.sim.material import default_material, material_region_interior
from btfkit.store.exr import read_exr_parts
from btfkit.store.fit import read_fit

OPTS = FitOptions(mode="fast", select="bic", n_lobes=1, isotropic=None, residual_rank=None, residual_max_rank=3)


@pytest.fixture(scope="module")
def cube(tmp_path_factory):
    grid = SampleGrid(6, 9, 1e-4)
    params, regions = default_material(grid, seed=0)
    dirs = bonn81().vectors[::4]  # 21 views × 21 lights
    path = tmp_path_factory.mktemp("cube") / "cube.zarr"
    return render_cube(path, params, dirs, dirs, noise_rel=0.01, seed=1, tile=3), params, regions


def _same(a, b):
    for x, y in [(a.params.rho_d, b.params.rho_d), (a.params.lobe_c, b.params.lobe_c), (a.params.lobe_n, b.params.lobe_n),
                 (a.rmse, b.rmse), (a.maps["n_lobes"], b.maps["n_lobes"]), (a.residual_s, b.residual_s)]:
        np.testing.assert_array_equal(x, y)


def test_fit_cube_writes_maps_residual_and_report(cube, tmp_path):
    c, truth, regions = cube
    res = fit_cube(c, tmp_path / "fit", OPTS, workers=1)
    back = read_fit(tmp_path / "fit")
    assert back.params.lobe_c.shape == (6, 9, 1, 3) and back.maps["n_lobes"].shape == (6, 9)
    assert back.residual_rank == res.residual_rank <= 3
    assert back.attrs["mode"] == "fast" and back.attrs["criterion"] == "bic"
    np.testing.assert_allclose(back.params.rho_d, res.params.rho_d.astype(np.float32))
    parts = read_exr_parts(tmp_path / "fit" / "params.exr")
    assert {"diffuse", "specular", "lobe0", "error", "model"} <= set(parts)
    np.testing.assert_array_equal(parts["model"]["n_lobes"], back.maps["n_lobes"].astype(np.float32))
    if back.residual_rank:
        assert parts["residual_basis"]["h0"].shape == (21, 21)
    assert (tmp_path / "fit" / "report.md").read_text().startswith("# Fit report")
    assert (tmp_path / "fit" / "maps.png").stat().st_size > 0
    # model selection: fewer lobes on the matte band than on the glossy one
    inner = material_region_interior(regions, 0)
    lobes = back.maps["n_lobes"]
    assert lobes[(regions == 0) & inner].mean() < lobes[(regions == 1) & inner].mean()
    s = back.attrs["summary"]
    assert sum(s["chosen_models"].values()) == 54 and s["tiles"] == 6


def test_resume_keeps_done_tiles_and_gives_the_same_result(cube, tmp_path):
    c, _, _ = cube
    first = fit_cube(c, tmp_path / "fit", OPTS, workers=1, report=False)
    tiles = sorted((tmp_path / "fit" / TILES_DIR).glob("tile_*.npz"))
    assert len(tiles) == 6
    tiles[0].unlink()
    tiles[1].write_bytes(b"damaged")  # a damaged tile is refitted
    seen = []
    again = fit_cube(c, tmp_path / "fit", OPTS, workers=1, report=False, progress=lambda d, t: seen.append(d))
    assert again.attrs["summary"]["tiles_resumed"] == 4 and seen[0] == 4 and seen[-1] == 6
    _same(first, again)
    # other options cannot resume these tiles: they are refitted
    other = fit_cube(c, tmp_path / "fit", OPTS.replace(seed=1), workers=1, report=False)
    assert other.attrs["summary"]["tiles_resumed"] == 0


def test_dask_results_are_identical_to_local(cube, tmp_path):
    distributed = pytest.importorskip("distributed")
    c, _, _ = cube
    local = fit_cube(c, tmp_path / "local", OPTS, workers=2, report=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as lc:
        remote = fit_cube(c, tmp_path / "dask", OPTS, scheduler=lc.scheduler_address, report=False)
    _same(local, remote)


def test_cli_fit(cube, tmp_path):
    c, _, _ = cube
    out = tmp_path / "cli"
    p = subprocess.run([sys.executable, "-m", "btfkit", "fit", str(c.path), "--out", str(out), "--mode", "fast",
                        "--lobes", "1", "--tolerance", "0.5", "--workers", "1", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["tiles"] == 6 and read_fit(out).attrs["criterion"] == "tolerance 0.5"
    bad = subprocess.run([sys.executable, "-m", "btfkit", "fit", str(c.path), "--out", str(out), "--lobe-type", "auto"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr and "--lobe-type" in bad.stderr


def test_residual_basis_comes_back_in_the_cube_direction_order(tmp_path):
    """With more directions than the fast passes keep, tiles are read with
    their columns sorted by direction group; a known separable residual
    s(x)·H(ω_i, ω_r) added to the cube must come back as the residual basis
    in the cube's (view, light) order (a permuted H would be uncorrelated)."""
    from btfkit.store.cube import write_cube
    from btfkit.fitting.synthetic import render_values

    grid = SampleGrid(4, 6, 1e-4)
    params, _ = default_material(grid, seed=2)
    dirs = bonn81().vectors[::3]  # 27 × 27 = 729 pairs > 256 + 256
    values = render_values(params, dirs, dirs)
    rng = np.random.default_rng(4)
    h = rng.normal(size=(len(dirs), len(dirs)))
    h /= np.linalg.norm(h)
    s = rng.uniform(0.5, 1.5, values.shape[2:])
    values = values + 0.2 * np.sqrt(np.mean(values**2)) * np.sqrt(h.size) * s[None, None] * h[:, :, None, None, None]
    V, L, R, C, _ = values.shape
    vd = np.broadcast_to(dirs[:, None, None].astype(np.float32), (V, R, C, 3))
    ld = np.broadcast_to(dirs[:, None, None].astype(np.float32), (L, R, C, 3))
    cube = write_cube(tmp_path / "c.zarr", values.astype(np.float32), np.zeros((V, L, R, C), np.uint8),
                      np.ascontiguousarray(vd), np.ascontiguousarray(ld),
                      {"working_space": "sRGB", "cos_included": True, "source": "synthetic"}, tile=2)
    res = fit_cube(cube, tmp_path / "fit", FitOptions(mode="fast", residual_rank=1), workers=1, report=False)
    got = res.residual_h[0].ravel()
    corr = abs(got @ h.ravel()) / np.linalg.norm(got)
    assert corr > 0.99, corr


def test_a_worker_opens_a_cube_again_when_it_was_written_anew(tmp_path):
    """Workers keep the opened cube (its direction tables are read whole on
    opening); a cube written anew at the same path is opened again."""
    from btfkit.fitting.driver import worker_cube

    params, _ = default_material(SampleGrid(3, 3, 1e-4), seed=0)
    path = tmp_path / "c.zarr"
    render_cube(path, params, bonn81().vectors[::20], bonn81().vectors[::20], tile=3)
    first = worker_cube(path)
    assert worker_cube(path) is first
    other = bonn81().vectors[1::20]
    render_cube(path, params, other, other, tile=3)
    again = worker_cube(path)
    assert again is not first
    np.testing.assert_allclose(again.view_dirs[:, 0, 0], other, atol=1e-6)


def test_maps_show_the_parameters_and_legend_the_codes(cube, tmp_path):
    """maps.png: diffuse, specular, exponent, anisotropy and error with colour bars over their full
    range (the RGB panel scaled so nothing clips); lobes, lobe shape and status as categorical maps
    whose legends name each code present with its texel count, and no colour bar."""
    import matplotlib.pyplot as plt

    from btfkit.fitting.options import FitStatus
    from btfkit.fitting.report import lobe_anisotropy, parameter_maps_figure

    res = fit_cube(cube[0], tmp_path / "fit", OPTS, workers=1, report=False)
    fig = parameter_maps_figure(res)
    panels = {ax.get_title().split("\n")[0]: ax for ax in fig.axes if ax.get_title()}
    assert {"diffuse ρd", "specular ρs, mean of channels", "exponent n, lobe 1", "relative RMSE",
            "lobes per texel", "lobe shape", "fit status"} <= set(panels)
    assert any(t.startswith("anisotropy of lobe 1") for t in panels)
    bars = [ax for ax in fig.axes if not ax.get_title() and ax.get_label() == "<colorbar>"]
    assert len(bars) == 4  # specular, exponent, anisotropy, error: the codes have legends instead
    rgb = panels["diffuse ρd"].images[0].get_array()
    assert float(np.max(rgb)) == pytest.approx(1.0)  # scaled to its maximum: no highlight clipped
    rel = panels["relative RMSE"].images[0]
    assert rel.norm.vmax == pytest.approx(float(np.nanmax(res.rel_rmse)))
    status = res.maps["status"]
    legend = [t.get_text() for t in panels["fit status"].get_legend().get_texts()]
    assert legend == [f"{FitStatus(v).name.lower().replace('_', ' ')}: {int(np.sum(status == v))}"
                      for v in np.unique(status)]
    lobes = [t.get_text() for t in panels["lobes per texel"].get_legend().get_texts()]
    assert sum(int(t.rsplit(": ", 1)[1]) for t in lobes) == status.size
    plt.close(fig)
    # anisotropy: 0 for a lobe with C_x = C_y, ±1 for a lobe along one axis only
    np.testing.assert_allclose(lobe_anisotropy(np.array([[-0.5, -0.5, 1.0], [-1.0, 0.0, 1.0], [0, 0.3, 1]])),
                               [0.0, 1.0, -1.0])


def test_a_worker_keeps_a_few_cubes_open_and_forgets_them_on_request(tmp_path):
    """OpenedCubes: the oldest cube is dropped beyond ``keep``; forget() drops all."""
    from btfkit.fitting.driver import OpenedCubes

    params, _ = default_material(SampleGrid(3, 3, 1e-4), seed=0)
    paths = [tmp_path / f"c{i}.zarr" for i in range(3)]
    for p in paths:
        render_cube(p, params, bonn81().vectors[::40], bonn81().vectors[::40], tile=3)
    held = OpenedCubes(keep=2)
    a, b = held.get(paths[0]), held.get(paths[1])
    assert held.get(paths[0]) is a and held.get(paths[1]) is b
    held.get(paths[2])  # a third: the first is closed
    assert held.get(paths[1]) is b and held.get(paths[0]) is not a
    held.forget()
    assert held.get(paths[1]) is not b

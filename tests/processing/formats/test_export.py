"""Export of a cube as OpenEXR images per direction: values, mask, header
attributes and file names."""

import colour
import numpy as np
import OpenEXR
import pytest

from btfkit.errors import DataError
from btfkit.geometry import bonn81, dome_rings, spherical_to_vector
from btfkit.store.cube import write_cube
from btfkit.store.export import bonn_angle, direction_file_name, export_exr, parse_direction_name

HALF_U = 2.0**-11  # half-float unit roundoff (11-bit significand)


def read(path):
    # copies: the File's header dict is emptied when the file closes
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return dict(f.header()), {k: np.array(c.pixels) for k, c in f.channels().items()}


@pytest.fixture
def cube(tmp_path):
    rng = np.random.default_rng(6)
    views = dome_rings("v", ((0.0, 1), (23.5, 3, 7.5)))
    lights = bonn81()
    V, L, R, C = len(views), 5, 3, 4
    data = rng.uniform(0.0, 50.0, size=(V, L, R, C, 3)).astype(np.float32)
    data[0, 0, 0, 0] = [1e-6, 0.0, 60000.0]  # tiny, zero, near the half maximum
    mask = (rng.random((V, L, R, C)) < 0.2).astype(np.uint8) * np.uint8(4)
    vd = np.broadcast_to(views.vectors[:, None, None, :], (V, R, C, 3)).astype(np.float32)
    ld = np.broadcast_to(lights.vectors[:L, None, None, :], (L, R, C, 3)).astype(np.float32)
    attrs = {"working_space": "sRGB", "cos_included": True,
             "view_theta_phi_deg": np.rad2deg(np.stack([views.theta, views.phi], -1)).tolist(),
             "light_theta_phi_deg": np.rad2deg(np.stack([lights.theta, lights.phi], -1))[:L].tolist()}
    return write_cube(tmp_path / "c.zarr", data, mask, vd, ld, attrs, tile=2), data, mask


def test_names_carry_the_angles():
    assert bonn_angle(15.0) == "015" and bonn_angle(30.0000008) == "030"  # float32 radians → degrees
    assert bonn_angle(7.5) == "007.5" and bonn_angle(23.46) == "023.5"
    name = direction_file_name(84, (15.0, 0.0), (15.0, 120.0))
    assert name == "00084_tl015_pl000_tv015_pv120.exr"
    assert direction_file_name(1, (23.5, 359.999), (0, -60.0), ".jpg", sep=" ") == "00001 tl023.5 pl000 tv000 pv300.jpg"
    assert parse_direction_name(name) == (15.0, 0.0, 15.0, 120.0)


@pytest.mark.parametrize("precision", ["half", "float"])
def test_every_direction_round_trips(cube, tmp_path, precision):
    """Float: exact.  Half: each value within its rounding, |x|·2⁻¹¹ (subnormals:
    half the smallest subnormal step 2⁻²⁵); the mask exactly; angles in the
    header and in the name."""
    c, data, mask = cube
    paths = export_exr(c, tmp_path / "exr", precision=precision)
    V, L = data.shape[:2]
    assert len(paths) == V * L
    names = {p.name for p in paths}
    for v in range(V):
        for l in range(L):
            name = direction_file_name(l * V + v, c.attrs["light_theta_phi_deg"][l], c.attrs["view_theta_phi_deg"][v])
            assert name in names
            header, ch = read(tmp_path / "exr" / name)
            rgb = np.stack([ch["R"], ch["G"], ch["B"]], -1).astype(np.float64)
            if precision == "float":
                assert ch["R"].dtype == np.float32
                np.testing.assert_array_equal(rgb, data[v, l])
            else:
                assert ch["R"].dtype == np.float16
                assert np.all(np.abs(rgb - data[v, l]) <= HALF_U * np.abs(data[v, l]) + 2.0**-25)
            assert ch["mask"].dtype == np.uint32
            np.testing.assert_array_equal(ch["mask"], mask[v, l])
            tl, pl, tv, pv = parse_direction_name(name)
            assert (header["btfkit_view_index"], header["btfkit_light_index"]) == (v, l)
            assert header["btfkit_view_theta_deg"] == pytest.approx(tv, abs=0.05)
            assert header["btfkit_light_phi_deg"] == pytest.approx(pl, abs=0.05)
            vt, vp = np.deg2rad([header["btfkit_view_theta_deg"], header["btfkit_view_phi_deg"]])
            np.testing.assert_allclose(header["btfkit_view_dir"], spherical_to_vector(vt, vp), atol=1e-6)
            assert header["btfkit_cos_included"] == 1
    srgb = colour.RGB_COLOURSPACES["sRGB"]
    np.testing.assert_allclose(header["chromaticities"], [*np.ravel(srgb.primaries), *srgb.whitepoint], atol=1e-7)


def test_selection_and_refusals(cube, tmp_path):
    c, data, _ = cube
    paths = export_exr(c.path, tmp_path / "sel", views=[3], lights=[0, 4], memory_bytes=1)
    assert sorted(p.name[:5] for p in paths) == [f"{0 * 4 + 3:05d}", f"{4 * 4 + 3:05d}"]
    with pytest.raises(DataError, match="view index 9 is out of range"):
        export_exr(c, tmp_path / "x", views=[9])
    big = tmp_path / "big.zarr"
    d = np.full((1, 1, 2, 2, 3), 1e5, np.float32)
    z = np.zeros((1, 2, 2, 3), np.float32)
    z[..., 2] = 1
    write_cube(big, d, np.zeros((1, 1, 2, 2), np.uint8), z, z, {"working_space": "sRGB", "cos_included": True})
    with pytest.raises(DataError, match="beyond the half range"):
        export_exr(big, tmp_path / "big")
    assert len(export_exr(big, tmp_path / "big", precision="float")) == 1

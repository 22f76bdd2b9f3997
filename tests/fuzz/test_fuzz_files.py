"""Fuzzing the readers of files from elsewhere: UBO2014 headers (and the
import they lead to), UBO2003 names and JPEGs, DNG/TIFF layouts."""

import shutil

import cv2
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from btfkit.processing.formats.ubo2003 import _decode, _Image, _LibjpegMessages, parse_ubo2003_name, srgb_to_linear_lut
from btfkit.processing.formats.ubo2014 import import_ubo2014, read_ubo2014_layout
from btfkit.processing.formats.ubo2014_write import encode_dfmf, write_bdi
from btfkit.processing.raw import decode_raw
from btfkit.rig.sim.dng import dng_bytes
from btfkit.rig.sim.sensor import SensorModel

from .conftest import fuzz_settings, mutated, run_case

# ---------------------------------------------------------------- UBO2014


def _ubo2014_seeds(folder):
    rng = np.random.default_rng(14)
    views = np.array([[0.0, 0.0], [0.5, 1.0], [0.9, 3.0]])
    lights = np.array([[0.1, 0.0], [0.6, 2.0]])
    W, H = 6, 4
    U = [rng.random((6, 2)) for _ in range(3)]
    S = [rng.random((W * H, 2)) for _ in range(3)]
    dfmf = encode_dfmf(U, S, views, lights, W, H, scalar_size=2)
    mask = rng.random((H, W)) > 0.3
    bdi = write_bdi(folder / "seed_bdi.btf", rng.random((H, W, 3, 2, 3)), views, lights, mask=mask,
                    scan_lines=2).read_bytes()
    return [dfmf, bdi]


_SEEDS_2014 = None


def _seeds_2014(tmp_path_factory):
    global _SEEDS_2014
    if _SEEDS_2014 is None:
        _SEEDS_2014 = _ubo2014_seeds(tmp_path_factory.mktemp("ubo2014"))
    return _SEEDS_2014


def _ubo2014_case(data: bytes, folder):
    path = folder / "case.btf"
    path.write_bytes(data)
    out = folder / "case.zarr"
    try:
        layout = read_ubo2014_layout(path)
        cube = import_ubo2014(path, out, tile=4)  # what the header declares is then allocated and written
        return layout, cube.shape
    finally:
        shutil.rmtree(out, ignore_errors=True)


@fuzz_settings(250)
@given(st.data())
def test_ubo2014_headers(tmp_path_factory, fuzz_dir, data):
    seed = data.draw(st.sampled_from(_seeds_2014(tmp_path_factory)))
    case = data.draw(mutated(seed, focus=400))
    run_case("UBO2014 headers", _ubo2014_case, case, fuzz_dir)


# ---------------------------------------------------------------- UBO2003

_NAMES = ["UBO2003/MANYFILES/tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg",
          "WoolPKNT256_00084_tl015_pl000_tv015_pv120.jpg", "x tl090 pl360 tv075 pv345.JPEG"]


@fuzz_settings(400)
@given(st.sampled_from(_NAMES).flatmap(lambda n: mutated(n.encode(), max_ops=3)).map(
    lambda b: b.decode("utf-8", "replace")) | st.text(max_size=60))
def test_ubo2003_names(name):
    run_case("UBO2003 names", parse_ubo2003_name, name)


def _jpeg_seeds():
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur((rng.random((24, 32, 3)) * 255).astype(np.uint8), (5, 5), 2)
    out = []
    for params in ([cv2.IMWRITE_JPEG_QUALITY, 90],
                   [cv2.IMWRITE_JPEG_QUALITY, 80, cv2.IMWRITE_JPEG_PROGRESSIVE, 1],
                   [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                    cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]):
        ok, buf = cv2.imencode(".jpg", img, params)
        assert ok
        out.append(buf.tobytes())
    return out


class _Bytes:
    """A UBO2003 source whose one image is the bytes under test."""

    def read(self, img):
        return img.key


_LUT = srgb_to_linear_lut()
_MESSAGES = _LibjpegMessages()


def _jpeg_case(data: bytes):
    rgb, saturated = _decode(_Bytes(), _Image("fuzz.jpg", data, len(data), (0.0, 0.0, 0.0, 0.0)), _LUT, None,
                             messages=_MESSAGES)
    assert rgb.dtype == np.float32 and np.isfinite(rgb).all()
    return rgb.shape


@fuzz_settings(300)
@given(st.sampled_from(_jpeg_seeds()).flatmap(lambda s: mutated(s, focus=700)))
def test_ubo2003_jpegs(data):
    run_case("UBO2003 JPEGs", _jpeg_case, data)


# ---------------------------------------------------------------- DNG / TIFF


def _dng_seed():
    s = SensorModel(width=32, height=24)
    mosaic = np.random.default_rng(1).integers(s.black_level, s.white_level, (s.height, s.width), dtype=np.uint16)
    return dng_bytes(mosaic, s, exposure_s=0.01, iso=100)


def _dng_case(data: bytes, folder):
    path = folder / "case.dng"
    path.write_bytes(data)
    img = decode_raw(path)
    assert np.isfinite(img.rgb).all()
    return img.rgb.shape


@fuzz_settings(250)
@given(mutated(_dng_seed(), focus=1200))
def test_dng_tiff_layouts(fuzz_dir, data):
    run_case("DNG/TIFF layouts", _dng_case, data, fuzz_dir)

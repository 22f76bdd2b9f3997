"""Previews that look right: auto exposure (Reinhard's key) and the ACES
filmic curve (Narkowicz's fit) roll highlights off instead of clipping."""

import argparse

import cv2
import numpy as np
import pytest

from btfkit.viewer.tonemap import KEY, auto_exposure, filmic


def test_filmic_curve_values_and_limits():
    x = np.array([0.0, 0.18, 1.0, 4.0, 16.0, 1e6, np.inf, -1.0])
    y = filmic(x)
    # f(x) = x(2.51x + 0.03) / (x(2.43x + 0.59) + 0.14), clipped to [0, 1]
    ref = x[:5] * (2.51 * x[:5] + 0.03) / (x[:5] * (2.43 * x[:5] + 0.59) + 0.14)
    np.testing.assert_allclose(y[:5], np.clip(ref, 0, 1), rtol=1e-12)
    assert y[0] == 0.0 and y[-1] == 0.0 and y[5] == 1.0 and y[6] == 1.0
    dense = filmic(np.linspace(0, 20, 2001))
    assert np.all(np.diff(dense) >= 0)  # monotone: no highlight darker than a lesser one
    assert filmic(4.0) < 1.0  # 4.5 stops above mid grey still short of white


def test_auto_exposure_maps_the_log_average_to_the_key_and_ignores_the_background():
    rng = np.random.default_rng(0)
    lit = rng.uniform(0.01, 3.0, (20, 20))
    img = np.zeros((40, 20, 3))
    img[:20] = lit[..., None]  # grey pixels: luminance = value; the rest is black background
    e = auto_exposure(img)
    assert e * np.exp(np.mean(np.log(lit))) == pytest.approx(KEY, rel=1e-12)
    assert auto_exposure(np.zeros((4, 4, 3))) == 1.0
    img[0, 0] = np.inf  # a non-finite pixel is not part of the average
    assert auto_exposure(img) == pytest.approx(e, rel=0.05)


def test_render_preview_keeps_the_highlight_unclipped(fitted, tmp_path):
    """The fit's glossy sphere under a light: linear at exposure 1 it clips
    (the highlight is brighter than white); the default preview (auto
    exposure, filmic) has no channel at 255 and keeps the highlight the
    brightest part."""
    from btfkit.cli.viewer import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    _, fit = fitted
    common = [str(fit), "--mesh", "sphere", "--size", "64x64", "--light", "30,180", "--view", "30,0"]
    a = parser.parse_args(["render", *common, "--exposure", "8", "--tonemap", "none", "-o", str(tmp_path / "lin.png")])
    assert a.run(a) == 0
    b = parser.parse_args(["render", *common, "-o", str(tmp_path / "pre.png")])
    assert b.run(b) == 0
    lin = cv2.imread(str(tmp_path / "lin.png"))
    pre = cv2.imread(str(tmp_path / "pre.png"))
    assert (lin == 255).any()  # the linear, over-exposed render clips …
    assert not (pre == 255).any() and pre.max() > 128  # … the preview does not, and is not dark
    from btfkit.store.exr import read_exr_rgb

    c = parser.parse_args(["render", *common, "-o", str(tmp_path / "lin.exr")])
    assert c.run(c) == 0
    linear = read_exr_rgb(tmp_path / "lin.exr")
    peak = np.unravel_index(np.argmax(linear.sum(axis=2)), linear.shape[:2])  # the true peak, not a clipped one
    assert pre.sum(axis=2)[peak] >= np.percentile(pre.sum(axis=2), 95)
    with pytest.raises(SystemExit):
        parser.parse_args(["render", *common, "--exposure", "-1", "-o", str(tmp_path / "x.png")])


def test_a_bright_highlight_stays_below_code_255_and_the_rest_is_not_black(tmp_path):
    """A dark diffuse surround and a highlight 400× (and 10⁶×) brighter:
    the exposure follows the luminance (the surround at the key), the
    logarithmic shoulder lands the brightest channel on code 254 and keeps
    the highlight's own gradient visible: a stop above the knee gets
    255·s·ln 2 codes, s = (D_WHITE − D(k)) / ln(white/k)."""
    from btfkit.viewer.render import save_png
    from btfkit.viewer.tonemap import KNEE_MIN, shoulder

    for peak in (40.0, 1e5):
        img = np.full((16, 16, 3), 0.1)
        img[4, 4:8] = np.linspace(0.5, 1.0, 4)[:, None] * [peak, 0.75 * peak, 0.5 * peak]
        e = auto_exposure(img)
        lum = img @ [0.2126, 0.7152, 0.0722]
        assert e == pytest.approx(KEY / np.exp(np.mean(np.log(lum))), rel=1e-12)  # the key, not the highlight
        k, s = shoulder(e * peak)
        assert k == pytest.approx(KNEE_MIN, rel=1e-12)  # more than two stops past the curve's top
        save_png(tmp_path / "h.png", img, exposure="auto", tonemap="filmic")
        codes = cv2.imread(str(tmp_path / "h.png"))[..., ::-1].astype(int)
        assert codes.max() == 254  # the brightest channel, just below white
        assert codes[0, 0].min() >= 100  # the surround near mid grey, not black
        red = codes[4, 4:8, 0]
        assert abs((red[-1] - red[0]) - 255 * s * np.log(2)) <= 1  # the highlight's own 2:1 gradient
        assert np.all(np.diff(red) >= 0)


def test_the_shoulder_joins_the_curve():
    """Continuous at the knee, monotone, below the plain curve, the
    brightest value on D_WHITE; the knee coming down from the curve's top
    (where white passes x_w: no jump) to the key over SHOULDER_STOPS."""
    from btfkit.viewer.tonemap import (D_WHITE, KNEE_MIN, SHOULDER_STOPS, X_D_WHITE, X_WHITE, display_encode,
                                       shoulder)

    assert shoulder(X_D_WHITE) is None and shoulder(np.nan) is None and X_D_WHITE < X_WHITE
    assert shoulder(X_D_WHITE * (1 + 1e-9))[0] == pytest.approx(X_D_WHITE, rel=1e-6)
    assert shoulder(X_D_WHITE * 2**SHOULDER_STOPS)[0] == pytest.approx(KNEE_MIN, rel=1e-12)
    for white in (6.5, 20.0, 500.0, 1e8):
        k, s = shoulder(white)
        assert KNEE_MIN <= k < X_D_WHITE
        x = np.sort(np.concatenate([np.geomspace(1e-4, white, 4001), [k * (1 - 1e-9), k, k * (1 + 1e-9)]]))
        d = display_encode(x, "filmic", white)
        assert np.all(np.diff(d) >= 0) and np.all(d <= display_encode(x, "filmic", X_D_WHITE) + 1e-12)
        assert display_encode(np.array(white), "filmic", white) == pytest.approx(D_WHITE, abs=1e-12)
        near = display_encode(np.array([k * (1 - 1e-9), k * (1 + 1e-9)]), "filmic", white)
        assert abs(near[1] - near[0]) < 1e-8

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
    peak = np.unravel_index(np.argmax(lin.sum(axis=2)), lin.shape[:2])
    assert pre.sum(axis=2)[peak] >= np.percentile(pre.sum(axis=2), 95)
    with pytest.raises(SystemExit):
        parser.parse_args(["render", *common, "--exposure", "-1", "-o", str(tmp_path / "x.png")])


def test_auto_exposure_keeps_a_bright_highlight_below_code_255(tmp_path):
    """A highlight 400× the rest: the key alone would clip it; the exposure
    is lowered until its brightest channel reaches X_WHITE, where the
    filmic curve's 8-bit code is still 254 — and the rest is not black."""
    from btfkit.viewer.render import save_png
    from btfkit.viewer.tonemap import X_WHITE, filmic

    img = np.full((16, 16, 3), 0.1)
    img[4:6, 4:6] = [40.0, 30.0, 20.0]
    e = auto_exposure(img)
    assert e == pytest.approx(X_WHITE / 40.0, rel=1e-12) and e < KEY / np.exp(np.mean(np.log(img @ [0.2126, 0.7152, 0.0722])))
    assert filmic(X_WHITE * 1.0001) > filmic(X_WHITE)  # still on the rising shoulder, not clipped flat
    save_png(tmp_path / "h.png", img, exposure="auto", tonemap="filmic")
    codes = cv2.imread(str(tmp_path / "h.png"))
    assert codes.max() == 254 and codes[0, 0].max() > 0

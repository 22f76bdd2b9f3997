"""Photon transfer (EMVA 1288) against the simulated sensor's physics, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from btfkit.calibration.noise import (PairStatistics, calibration_with_noise, pair_statistics, photon_transfer)
from btfkit.cli.radiometric import noise_pairs
from btfkit.config import CameraConfig, IntrinsicsPrior, PosePrior, default_rig
from btfkit.errors import DataError
from btfkit.processing.build import noise_model_from_rig
from btfkit.rig.sim.dome import SimDome
from btfkit.rig.sim.radiometric_scenes import photon_transfer_frames
from btfkit.store.calibration import noise_model_of, read_calibration, write_calibration


@pytest.fixture(scope="module")
def dome():
    """One 320×240 camera of the default sensor (3 e⁻/DN, 3 e⁻ read noise, 5 e⁻/s dark current)."""
    rig = default_rig()
    cam = CameraConfig(id="a", serial="S1", pose=PosePrior(position=(0.0, 0.0, 0.6), up=(0.0, 1.0, 0.0)),
                       intrinsics=IntrinsicsPrior(width=320, height=240, focal_px=2400.0))
    return SimDome(rig.model_copy(update={"cameras": [cam]}))


def _files(frames, folder, kind):
    paths = []
    for i, (a, b, _) in enumerate(frames[kind]):
        for k, data in enumerate((a, b)):
            p = folder / f"{kind}{i}{'ab'[k]}.dng"
            p.write_bytes(data)
            paths.append(p)
    return paths


@pytest.fixture(scope="module")
def measured(dome, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ptc")
    frames = photon_transfer_frames(dome, "a", np.linspace(0.1, 1.0, 8), seed=3)
    flats, white = noise_pairs(_files(frames, folder, "flat"), "flat")
    darks, _ = noise_pairs(_files(frames, folder, "dark"), "dark")
    return photon_transfer(flats, darks, white), folder


def test_gain_read_noise_and_dark_current_are_the_sensors(dome, measured):
    """Each channel's figures match the sensor's within 4 of their own 1σ
    (the regression's) and within the 5 % the calibration promises; the
    simulated sensor is linear, so the linearity error is only noise: the
    pairs' means scatter by σ/√N ≈ 0.02 % of the signal or less."""
    res, _ = measured
    s = dome.sensor("a")
    assert res.n_flat_pairs == 8 and res.n_dark_pairs == 8
    for c, ch in res.channels.items():
        k_true = 1.0 / s.gain_e_per_dn
        assert abs(ch.gain_dn_per_e - k_true) <= 4 * ch.gain_sigma, c
        assert abs(ch.gain_dn_per_e / k_true - 1) < 0.05, c
        assert abs(ch.read_noise_e - s.read_noise_e) <= 4 * ch.read_noise_sigma_e, c
        assert abs(ch.read_noise_e / s.read_noise_e - 1) < 0.05, c
        assert abs(ch.dark_current_e_per_s - s.dark_current_e_per_s) <= 4 * ch.dark_current_sigma_e_per_s, c
        assert 0 <= ch.linearity_error_percent < 0.1, c
        assert ch.n_pairs_fit >= 2


def test_pair_statistics_per_photosite():
    """The variance of an average of n photosites is σ²/n: multiplied back by n."""
    rng = np.random.default_rng(0)
    shape = (400, 400, 3)
    sigma = np.array([2.0, 2.0 / np.sqrt(2), 3.0])  # G: the mean of two photosites of σ = 2
    a = 100 + rng.normal(0, 1, shape) * sigma
    b = 100 + rng.normal(0, 1, shape) * sigma
    st = pair_statistics(a, b, 0.01)
    n = shape[0] * shape[1]
    expected = np.array([4.0, 4.0, 9.0])
    assert np.all(np.abs(st.variance - expected) < 4 * expected * np.sqrt(2 / n))
    assert np.all(np.abs(st.mean - 100) < 4 * sigma / np.sqrt(2 * n))


def _stats(t, mean, var):
    return PairStatistics(t, np.full(3, mean), np.full(3, var), 10_000, 0.0)


def test_linearity_error_sees_a_compressed_response():
    """A response that bends by 2 % at the top gives a linearity error of the
    order of a per cent; the same pairs made linear give 0."""
    ts = np.linspace(0.1, 1.0, 10)
    k, sat = 0.5, 16000.0
    darks = [_stats(t, 0.0, 1.0) for t in (0.1, 1.0)]
    linear = [_stats(t, 12000 * t, 1.0 + k * 12000 * t) for t in ts]
    bent = [_stats(t, 12000 * t * (1 - 0.02 * t**2), 1.0 + k * 12000 * t) for t in ts]
    assert photon_transfer(linear, darks, sat).channels["G"].linearity_error_percent < 1e-9
    le = photon_transfer(bent, darks, sat).channels["G"].linearity_error_percent
    assert 0.2 < le < 2.0


def test_refusals(tmp_path, dome):
    frames = photon_transfer_frames(dome, "a", [0.01, 0.02], seed=1)
    a, b = tmp_path / "a.dng", tmp_path / "b.dng"
    a.write_bytes(frames["flat"][0][0])
    b.write_bytes(frames["flat"][1][0])  # another exposure
    with pytest.raises(DataError, match=r"a\.dng, .*b\.dng: the frames of a flat pair must share one exposure time "
                                        r"\(0\.01 s and 0\.02 s\)"):
        noise_pairs([a, b], "flat")
    with pytest.raises(DataError, match="b.dng: the last dark frame has no partner"):
        noise_pairs([a, a, b], "dark")
    darks = [_stats(0.1, 0.0, 1.0)]
    flats = [_stats(t, 1000 * t, 1.0 + 500 * t) for t in (0.1, 0.2)]
    with pytest.raises(DataError, match="1 dark pair"):
        photon_transfer(flats, darks, 16000.0)
    darks = [_stats(0.1, 0.0, 1.0), _stats(0.1, 0.0, 1.0)]
    with pytest.raises(DataError, match="two exposure times"):
        photon_transfer(flats, darks, 16000.0)
    darks = [_stats(0.1, 0.0, 1.0), _stats(0.2, 0.0, 1.0)]
    unlit = [_stats(t, 0.01, 1.0) for t in (0.1, 0.2)]
    with pytest.raises(DataError, match="does not grow"):
        photon_transfer(unlit, darks, 16000.0)
    saturated = [_stats(t, 15000.0, 1.0) for t in (0.1, 0.2)]
    with pytest.raises(DataError, match="below 70 % of saturation"):
        photon_transfer(saturated, darks, 16000.0)


def test_noise_goes_into_the_calibration_and_the_hdr_weights(dome, measured, tmp_path):
    """Round trip through the file; processing's noise model takes the
    calibration's (per camera) over the rig's typed values."""
    res, _ = measured
    cal = calibration_with_noise(dome.true_calibration(), {"a": res}, source="test")
    path = tmp_path / "cal.json"
    write_calibration(path, cal)
    back = read_calibration(path)
    gain, read_dn = noise_model_of(back, "a")
    ks = [ch.gain_dn_per_e for ch in res.channels.values()]
    assert gain == pytest.approx(1 / np.mean(ks))
    assert read_dn == pytest.approx(np.mean([ch.read_noise_dn for ch in res.channels.values()]))
    typed = {"sim": {"sensor": {"gain_e_per_dn": 9.0, "read_noise_e": 9.0}}}
    assert noise_model_from_rig(typed, back) == (gain, read_dn)
    assert noise_model_from_rig(typed, dome.true_calibration()) == (9.0, 1.0)
    assert noise_model_of(back, "other") is None
    with pytest.raises(DataError, match="calibration has no camera 'zz'"):
        calibration_with_noise(cal, {"zz": res}, source="test")


def test_a_bad_noise_section_names_its_field(dome, measured, tmp_path):
    import json

    res, _ = measured
    path = tmp_path / "cal.json"
    write_calibration(path, calibration_with_noise(dome.true_calibration(), {"a": res}, source="test"))
    d = json.loads(path.read_text())
    d["noise"]["cameras"]["a"]["channels"]["G"]["gain_dn_per_e"] = -1
    path.write_text(json.dumps(d))
    with pytest.raises(DataError, match=r"noise\.cameras\.a\.channels\.G\.gain_dn_per_e: every entry must be > 0"):
        read_calibration(path)
    d["noise"]["cameras"]["b"] = d["noise"]["cameras"].pop("a")
    path.write_text(json.dumps(d))
    with pytest.raises(DataError, match=r"noise\.cameras\.b: no such camera"):
        read_calibration(path)

"""The frame check: intact raws pass, damaged ones are caught, saturation is counted."""

from pathlib import Path

import numpy as np
import pytest

from btfkit.rig.camera_link import PTPCameraLink
from btfkit.rig.frame_check import CorruptFrameError, check_raw_frame
from btfkit.rig.sim.dng import dng_bytes
from btfkit.rig.sim.ptp_responder import PTPResponder
from btfkit.rig.sim.ptpip_server import PTPIPServer
from btfkit.rig.sim.sensor import SensorModel

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"


def sensor():
    return SensorModel(width=96, height=64, black_level=512, white_level=16383, gain_e_per_dn=1.5, read_noise_e=3.0,
                       sensitivity=np.ones(3))


def frame(saturated_pixels=0, seed=0):
    s = sensor()
    mosaic = np.random.default_rng(seed).integers(600, 12000, (s.height, s.width)).astype(np.uint16)
    mosaic.ravel()[:saturated_pixels] = s.white_level
    return dng_bytes(mosaic, s, exposure_s=0.01, iso=100)


def test_intact_frame_passes_with_its_digest():
    check = check_raw_frame(frame(saturated_pixels=61))
    assert check.digest_checked
    assert check.saturated_fraction == pytest.approx(61 / (96 * 64))


def test_every_flipped_pixel_bit_is_caught():
    import io

    import tifffile

    data = frame()
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        start, count = tif.pages[0].dataoffsets[0], tif.pages[0].databytecounts[0]
    assert count == 2 * 96 * 64
    for pos in np.random.default_rng(1).choice(np.arange(start, start + count), 40, replace=False):
        bad = bytearray(data)
        bad[pos] ^= 0x01  # one bit of one pixel: MD5 sees it
        with pytest.raises(CorruptFrameError, match="NewRawImageDigest"):
            check_raw_frame(bytes(bad))


def test_truncated_and_garbled_headers_are_caught():
    data = frame()
    for cut in (10, 100, len(data) // 2, len(data) - 1000):
        with pytest.raises(CorruptFrameError, match="frame"):
            check_raw_frame(data[:cut])
    with pytest.raises(CorruptFrameError):
        check_raw_frame(b"\0" * 4 + data[4:])


def test_a_raw_without_digest_is_decoded_only():
    kdc = SHARED / "raw" / "kodak_dc50.kdc"
    if not kdc.exists():
        pytest.skip("shared test data not present")
    check = check_raw_frame(kdc.read_bytes())
    assert not check.digest_checked
    assert 0.0 <= check.saturated_fraction < 1.0


def test_link_downloads_a_corrupt_frame_again():
    frames = [frame(seed=k) for k in range(4)]
    responder = PTPResponder(lambda t, iso: frames[len(responder.rendered)], serial="C1")
    with PTPIPServer(responder) as server:
        link = PTPCameraLink("c", "C1", server.url, timeout_s=2, capture_timeout_s=2)
        with link:
            responder.faults.corrupt_next_object = True
            shot = link.capture(0.01, 100)
            assert shot.data == frames[0]
            assert shot.check.digest_checked
            assert link.stats.corrupt == 1
            assert len(responder.rendered) == 1 and not responder.objects
            # a camera that wrote a damaged file: every download fails, a clear
            # error, and the frame is left on its card
            broken = bytearray(frames[1])
            broken[len(broken) // 2] ^= 0xFF
            frames[1] = bytes(broken)
            with pytest.raises(Exception, match="3 downloads of the frame failed"):
                link.capture(0.01, 100)
            assert len(responder.objects) == 1

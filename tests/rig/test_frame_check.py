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


# -- the digest from the stored strips against LibRaw's decode ------------------------------------

def minimal_dng(mosaic, *, byteorder="<", rowsperstrip=None, active=None, white=16383):
    """A CFA DNG written by tifffile in the layouts the strip path must take or leave to LibRaw."""
    import hashlib
    import io

    import tifffile

    digest = hashlib.md5(np.ascontiguousarray(mosaic, dtype="<u2").tobytes()).digest()  # DNG 1.4: 16-bit LE, row scan
    tags = [(33421, "H", 2, (2, 2), True), (33422, "B", 4, (0, 1, 1, 2), True), (50706, "B", 4, (1, 4, 0, 0), True),
            (50708, "s", 0, "test", True), (50714, "I", 1, 512, True), (50717, "I", 1, white, True),
            (51111, "B", 16, tuple(digest), True)]
    if active is not None:
        tags.append((50829, "I", 4, active, True))  # ActiveArea: top, left, bottom, right
    buf = io.BytesIO()
    with tifffile.TiffWriter(buf, byteorder=byteorder) as tw:
        tw.write(mosaic, photometric="cfa", compression=None, rowsperstrip=rowsperstrip, extratags=tags, metadata=None)
    return buf.getvalue()


def libraw_reference(data, margin=0.98):
    """What a full decode says: LibRaw's unpacked pixels hashed (as processing does), saturation on its visible area."""
    import io

    import rawpy

    from btfkit.rig.frame_check import raw_pixels_digest

    with rawpy.imread(io.BytesIO(data)) as r:
        visible = r.raw_image_visible
        return raw_pixels_digest(r.raw_image), float(np.count_nonzero(visible >= margin * r.white_level)) / visible.size


def saturated_mosaic(shape, seed=0):
    m = np.random.default_rng(seed).integers(500, 16000, shape).astype(np.uint16)
    m[:3] = 16383  # the first rows at the white level
    m[5, :7] = int(np.ceil(0.98 * 16383))  # exactly at the threshold counts, one below does not
    m[6, :7] = int(np.ceil(0.98 * 16383)) - 1
    return m


@pytest.mark.parametrize("layout", [{}, {"rowsperstrip": 16}, {"active": (2, 4, 62, 90)}, {"rowsperstrip": 7}])
def test_strip_digest_and_saturation_equal_libraws_decode(layout):
    from btfkit.rig.frame_check import raw_strips

    data = minimal_dng(saturated_mosaic((64, 96)), **layout)
    strips = raw_strips(data)
    assert strips is not None
    digest, saturated = libraw_reference(data)
    assert strips.pixels_digest() == digest == strips.digest
    check = check_raw_frame(data)
    assert check.digest_checked and check.saturated_fraction == saturated


def test_simulator_dngs_take_the_strip_path_with_libraws_answers():
    from btfkit.rig.frame_check import raw_strips

    for seed, saturated_pixels in ((0, 0), (1, 61), (2, 96 * 64)):
        data = frame(saturated_pixels=saturated_pixels, seed=seed)
        strips = raw_strips(data)
        assert strips is not None and strips.visible == (0, 0, 64, 96)
        digest, saturated = libraw_reference(data)
        assert strips.pixels_digest() == digest
        assert check_raw_frame(data).saturated_fraction == saturated == saturated_pixels / (96 * 64)


def test_layouts_the_digest_cannot_read_in_place_go_through_libraw():
    from btfkit.rig.frame_check import raw_strips

    big_endian = minimal_dng(saturated_mosaic((64, 96)), byteorder=">")
    assert raw_strips(big_endian) is None  # stored big-endian: the digest is of little-endian pixels
    digest, saturated = libraw_reference(big_endian)
    check = check_raw_frame(big_endian)
    assert check.digest_checked and check.saturated_fraction == saturated
    bad = bytearray(big_endian)
    bad[-5] ^= 0x10  # a pixel near the end
    with pytest.raises(CorruptFrameError, match="NewRawImageDigest"):
        check_raw_frame(bytes(bad))


def test_strip_path_and_full_decode_agree_on_every_corrupted_download():
    """The simulator's corrupt-download fault (16 inverted bytes anywhere, header included), many seeds:
    the check refuses exactly the downloads a full decode refuses — LibRaw cannot read them, or their
    decoded pixels miss the digest (a file whose digest tag itself is unreadable is vouched for by the
    decode alone, as before)."""
    from btfkit.rig.frame_check import stored_raw_digest

    data = frame(saturated_pixels=61)
    responder = PTPResponder(lambda t, iso: data, serial="C1")
    refused = 0
    for handle in range(60):
        bad = responder.corrupted(data, handle)
        try:
            digest, _ = libraw_reference(bad)
            stored = stored_raw_digest(bad, "x")
            full_ok = stored is None or digest == stored
        except Exception:
            full_ok = False
        try:
            check_raw_frame(bad)
            fast_ok = True
        except CorruptFrameError:
            fast_ok = False
        assert fast_ok == full_ok, handle
        refused += not fast_ok
    assert refused >= 55


def test_header_damage_the_pixels_survive_is_judged_as_libraw_judges_it():
    """Every single inverted byte of the header (before the pixels): the check refuses it exactly when a full
    decode cannot read the file or its pixels miss the digest, and otherwise measures LibRaw's saturation."""
    import io

    import tifffile

    from btfkit.rig.frame_check import stored_raw_digest

    data = frame(saturated_pixels=61)
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        start = tif.pages[0].dataoffsets[0]
    disagreements = []
    for pos in range(0, start):
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        bad = bytes(bad)
        try:
            digest, saturated = libraw_reference(bad)
            stored = stored_raw_digest(bad, "x")
            full = saturated if stored is None or digest == stored else None
        except Exception:
            full = None
        try:
            fast = check_raw_frame(bad).saturated_fraction
        except CorruptFrameError:
            fast = None
        if fast != full:
            disagreements.append((pos, fast, full))
    assert not disagreements

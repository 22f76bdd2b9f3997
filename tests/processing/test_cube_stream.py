"""The streaming cube writer: round trips, atomicity, bounded memory."""

import tracemalloc

import numpy as np
import pytest

from btfkit.store.cube import ImageStaging, create_cube, mask_reasons, open_cube, write_cube

ATTRS = {"working_space": "sRGB", "cos_included": True}


def _cube(rng, shape):
    V, L, R, C, CH = shape
    data = rng.normal(size=shape).astype(np.float32)
    mask = rng.integers(0, 64, size=(V, L, R, C), dtype=np.uint8)
    vd = rng.normal(size=(V, R, C, 3)).astype(np.float32)
    ld = rng.normal(size=(L, R, C, 3)).astype(np.float32)
    return data, mask, vd, ld


@pytest.mark.parametrize("block_bytes", [1, 10_000, 1 << 30])
def test_images_in_any_order_round_trip_exactly(tmp_path, block_bytes):
    """Images written in random order through the staging file (blocks of one
    tile up to the whole cube) read back bit for bit, edge tiles included."""
    rng = np.random.default_rng(0)
    shape = (3, 4, 19, 23, 3)  # 19, 23: partial edge tiles of 8
    data, mask, vd, ld = _cube(rng, shape)
    with create_cube(tmp_path / "c.zarr", shape, tile=8, attrs=ATTRS, block_bytes=block_bytes) as w:
        for k in rng.permutation(12):
            v, l = divmod(int(k), 4)
            w.write_image(v, l, data[v, l], mask[v, l])
        w.write_directions(vd, ld)
    cube = open_cube(tmp_path / "c.zarr")
    assert cube.data.chunks == (3, 4, 8, 8, 3) and cube.tile == 8
    np.testing.assert_array_equal(cube.data[...], data)
    np.testing.assert_array_equal(cube.mask[...], mask)
    np.testing.assert_array_equal(cube.view_dirs, vd)
    np.testing.assert_array_equal(cube.light_dirs, ld)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no staging or temp folder left


def test_write_cube_and_tiles_agree(tmp_path):
    rng = np.random.default_rng(1)
    shape = (2, 3, 16, 12, 3)
    data, mask, vd, ld = _cube(rng, shape)
    a = write_cube(tmp_path / "a.zarr", data, mask, vd, ld, ATTRS, tile=4)
    with create_cube(tmp_path / "b.zarr", shape, tile=4, attrs=ATTRS) as w:
        for r0, r1, c0, c1 in w.tiles():
            w.write_tile(r0, c0, data[:, :, r0:r1, c0:c1], mask[:, :, r0:r1, c0:c1])
        w.write_directions(vd, ld)
    b = open_cube(tmp_path / "b.zarr")
    np.testing.assert_array_equal(a.data[...], b.data[...])
    np.testing.assert_array_equal(a.mask[...], b.mask[...])
    # the same attributes, but each cube is its own: its creation id
    assert a.attrs.pop("creation_id") != b.attrs.pop("creation_id")
    assert a.attrs == b.attrs


def test_failure_leaves_the_old_cube_and_no_temporaries(tmp_path):
    rng = np.random.default_rng(2)
    shape = (2, 2, 8, 8, 3)
    data, mask, vd, ld = _cube(rng, shape)
    write_cube(tmp_path / "c.zarr", data, mask, vd, ld, ATTRS, tile=4)
    with pytest.raises(RuntimeError, match="never written"):
        with create_cube(tmp_path / "c.zarr", shape, tile=4, attrs=ATTRS) as w:
            w.write_image(0, 0, data[0, 0] + 1, mask[0, 0])
            w.write_directions(vd, ld)  # three images missing: commit refuses
    with pytest.raises(ValueError):
        with create_cube(tmp_path / "c.zarr", shape, tile=4, attrs=ATTRS) as w:
            w.write_tile(2, 0, data[:, :, 2:6], mask[:, :, 2:6])  # not on a tile boundary
    np.testing.assert_array_equal(open_cube(tmp_path / "c.zarr").data[...], data)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.zarr"]


def test_staging_memory_is_one_block_not_the_cube(tmp_path):
    """Writing a 61 MiB cube image by image with 1 MiB blocks: the traced
    peak allocation stays below the direction maps that opening the cube
    reads (14 MiB) plus 8 MiB.  What is alive at once while writing: one
    image and its scaled copy (2 × 0.75 MiB), one block (≤ 1 MiB), zarr's
    encoded copy of the chunks being written (≤ the block) and one
    direction map (0.75 MiB); the bound leaves room for zarr's buffers, not
    for the cube."""
    V, L, R, C, CH = 9, 9, 256, 256, 3
    nbytes = V * L * R * C * CH * 4
    img = np.random.default_rng(3).normal(size=(R, C, CH)).astype(np.float32)
    mask = np.zeros((R, C), np.uint8)
    tracemalloc.start()
    try:
        with create_cube(tmp_path / "m.zarr", (V, L, R, C, CH), tile=16, attrs=ATTRS, block_bytes=1 << 20) as w:
            assert w.staging.block_nbytes <= 1 << 20
            for v in range(V):
                for l in range(L):
                    w.write_image(v, l, img * (v * L + l), mask)
            w.write_directions(np.tile([0, 0, 1.0], (V, 1)), np.tile([0, 0, 1.0], (L, 1)))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    dirs = (V + L) * R * C * 3 * 4
    assert peak < dirs + (8 << 20) < nbytes / 2, f"peak {peak / 2**20:.1f} MiB for a {nbytes / 2**20:.1f} MiB cube"
    cube = open_cube(tmp_path / "m.zarr")
    np.testing.assert_array_equal(cube.data[4, 5], img * 41)


def test_staging_refuses_wrong_shapes(tmp_path):
    s = ImageStaging(tmp_path / "s", (2, 2, 4, 4, 3), 4)
    with pytest.raises(ValueError):
        s.write_image(0, 0, np.zeros((4, 5, 3)), np.zeros((4, 5)))
    with pytest.raises(IndexError):
        s.write_image(2, 0, np.zeros((4, 4, 3)), np.zeros((4, 4)))
    s.remove()
    assert not (tmp_path / "s").exists()


def test_mask_reasons_names_every_bit():
    assert mask_reasons(0) == []
    assert mask_reasons(1 | 4 | 32) == ["saturated", "unseen", "dark"]

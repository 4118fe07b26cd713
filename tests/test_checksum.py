"""pbf's Fletcher-32 is HDF5's: a chunk written whole with the checksum computed here is stored
byte for byte as HDF5's filter stores it, reads back verified, and damage in it is caught."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from pbfcli.trajectory import checksum, layout


@pytest.mark.parametrize("values", [
    np.arange(3000, dtype=np.float32).reshape(1000, 3) * 1.5,
    np.linspace(-1e9, 1e9, 777),  # float64
    np.full(5, 255, dtype=np.uint8),  # odd byte count, sums that fold to 0xffff
    np.zeros(7, dtype=np.uint8),
    np.random.default_rng(1).integers(0, 2**16, 100_003, dtype=np.uint16).astype(">u2"),
], ids=["float32", "float64", "odd-ff", "zeros", "words"])
def test_the_chunk_bytes_are_those_hdf5_s_filter_stores(tmp_path, values):
    with h5py.File(tmp_path / "f.h5", "w") as f:
        ds = f.create_dataset("x", data=values, chunks=values.shape, fletcher32=True)
        _, stored = ds.id.read_direct_chunk((0,) * values.ndim)
    assert bytes(checksum.chunk_bytes(values)) == stored


def test_put_rows_writes_whole_chunks_that_read_back_and_catch_damage(tmp_path):
    n = 20_000  # 240 kB rows: above DIRECT_CHUNK_BYTES, so they go as whole chunks
    rows = np.random.default_rng(2).random((n, 3)).astype(np.float32)
    path = tmp_path / "f.h5"
    with h5py.File(path, "w") as f:
        ds = layout.appendable(f, "points", (3,), np.float32, n)
        assert layout._whole_chunk(ds, 0, rows) == checksum.available()
        for frame in range(3):
            layout.put_rows(ds, frame * n, rows + frame)
        layout.put_rows(ds, n, rows - 1)  # a frame written again in place
        with h5py.File(tmp_path / "ref.h5", "w") as g:  # the same through HDF5's filter
            ref = g.create_dataset("points", data=np.concatenate([rows, rows - 1, rows + 2]),
                                   chunks=(n, 3), fletcher32=True)
            for frame in range(3):
                assert ds.id.read_direct_chunk((frame * n, 0)) == \
                    ref.id.read_direct_chunk((frame * n, 0))
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["points"][n:2 * n], rows - 1)
        offset = f["points"].id.get_chunk_info_by_coord((2 * n, 0)).byte_offset
    data = bytearray(path.read_bytes())
    data[offset + 1000] ^= 0x04
    path.write_bytes(bytes(data))
    with h5py.File(path, "r") as f:
        f["points"][:n]  # the other chunks read
        with pytest.raises(OSError, match="(?i)checksum|filter"):
            f["points"][2 * n:]

"""pbf's Fletcher-32 is HDF5's: a chunk written whole with the checksum computed here is stored
byte for byte as HDF5's filter stores it, reads back verified, and damage in it is caught."""

from __future__ import annotations

import subprocess
import sys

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
    # the paths of the sums: a short chunk, rows of about sqrt(n) words (with a partial last
    # row), rows of 65535 words (with a partial last row), and every word at its largest
    np.random.default_rng(3).integers(0, 2**16, checksum.SHORT_WORDS, dtype=np.uint16),
    np.random.default_rng(4).integers(0, 2**16, checksum.SHORT_WORDS + 1, dtype=np.uint16),
    np.random.default_rng(5).integers(0, 2**16, 3 * checksum.MODULUS + 17, dtype=np.uint16),
    np.random.default_rng(6).integers(0, 2**16, checksum.LONG_ROWS_FROM + 3, dtype=np.uint16),
    np.full(checksum.LONG_ROWS_FROM + 2 * checksum.MODULUS, 0xFFFF, dtype=np.uint16),
    np.full(checksum.SHORT_WORDS + 7, 0xFF, dtype=np.uint8),  # odd, past the short path
], ids=["float32", "float64", "odd-ff", "zeros", "words", "short", "rows", "rows-tail",
        "long-rows", "long-ffff", "odd-rows"])
def test_the_chunk_bytes_are_those_hdf5_s_filter_stores(tmp_path, values):
    with h5py.File(tmp_path / "f.h5", "w") as f:
        ds = f.create_dataset("x", data=values, chunks=values.shape, fletcher32=True)
        _, stored = ds.id.read_direct_chunk((0,) * values.ndim)
    assert bytes(checksum.chunk_bytes(values)) == stored


def test_column_sums_taken_over_several_passes_give_hdf5_s_checksum(tmp_path, monkeypatch):
    monkeypatch.setattr(checksum, "ROWS_PER_PASS", 3)  # a huge chunk's passes, on a small one
    values = np.random.default_rng(7).integers(0, 2**16, checksum.LONG_ROWS_FROM + 99,
                                               dtype=np.uint16)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        ds = f.create_dataset("x", data=values, chunks=values.shape, fletcher32=True)
        _, stored = ds.id.read_direct_chunk((0,))
    assert bytes(checksum.chunk_bytes(values)) == stored


def test_writing_frames_compiles_nothing(tmp_path):
    """The checksums of a frame's chunks are NumPy's: a run's writer imports no JIT."""
    code = f"""
import sys
import numpy as np
from pbfcli.metrics import FrameMetrics
from pbfcli.params import SimParams
from pbfcli.scene import load_scene
from pbfcli.trajectory.writer import TrajectoryWriter
scene = load_scene("dam_break", ["simulation.precision=float32"])
n = 20_000
x = np.random.default_rng(0).random((n, 3), dtype=np.float32)
with TrajectoryWriter({str(tmp_path / "t.h5")!r}, scene=scene, params=SimParams.from_scene(scene),
                      n_particles=n, backend="cpu", device="test") as writer:
    for k in range(2):
        writer.write_frame(x, x, x[:, 0] + 1, FrameMetrics(0.1 * k, k, 0, 0, 0, 0, 0, 0, 4))
print(sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite")))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_put_rows_writes_whole_chunks_that_read_back_and_catch_damage(tmp_path):
    n = 20_000  # 240 kB rows, a frame's points: each written as its whole chunk
    rows = np.random.default_rng(2).random((n, 3)).astype(np.float32)
    path = tmp_path / "f.h5"
    with h5py.File(path, "w") as f:
        ds = layout.appendable(f, "points", (3,), np.float32, n)
        assert layout.Appendable(ds).whole_chunks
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


@pytest.mark.parametrize("shape_tail, dtype", [((), np.float64), ((4,), np.int64),
                                               ((3,), np.float32)])
def test_rows_written_one_at_a_time_are_stored_as_hdf5_s_filter_stores_them(tmp_path,
                                                                            shape_tail, dtype):
    """A dataset growing a row a frame: each row's chunk is rewritten whole, its checksum
    following the row's change; the stored chunks are HDF5's, byte for byte, also where a
    row is written again (a resumed frame) and where the writer reopens the file."""
    rows = np.random.default_rng(8).integers(-1000, 1000, (150, *shape_tail)).astype(dtype)
    rows[10:80] = 0  # zeros across a chunk boundary: a whole chunk of zeros
    rows[100] = np.iinfo(np.int16).max if dtype == np.int64 else rows[100]
    path = tmp_path / "f.h5"
    with h5py.File(path, "w") as f:
        ds = layout.appendable(f, "x", shape_tail, dtype, layout.FRAME_ROW_CHUNK)
        table = layout.Appendable(ds)
        for k in range(120):
            layout.put_rows(table, k, rows[k])
        layout.put_rows(table, 70, rows[70] + 1)  # in a chunk it has left
        layout.put_rows(table, 70, rows[70])
    with h5py.File(path, "r+") as f:  # reopened: the chunk in progress is read back first
        table = layout.Appendable(f["x"])
        layout.put_rows(table, 119, rows[119] - 1)  # the frame in flight, written again
        for k in range(119, 150):
            layout.put_rows(table, k, rows[k])
        with h5py.File(tmp_path / "ref.h5", "w") as g:
            ref = g.create_dataset("x", data=rows, chunks=f["x"].chunks, fletcher32=True,
                                   maxshape=(None, *shape_tail))
            assert f["x"].shape == ref.shape
            for first in range(0, 150, layout.FRAME_ROW_CHUNK):
                coord = (first,) + (0,) * len(shape_tail)
                assert f["x"].id.read_direct_chunk(coord) == ref.id.read_direct_chunk(coord)
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["x"][:], rows)

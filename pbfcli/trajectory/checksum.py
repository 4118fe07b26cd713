"""HDF5's Fletcher-32 checksum of a chunk, computed outside HDF5 so a frame's large chunks can be
written whole (``H5Dwrite_chunk``) instead of through HDF5's filter pipeline.

HDF5 computes Fletcher-32 in its filter one 16-bit word at a time under the library's lock: for
a frame of a million particles it costs more than writing the frame. The same checksum computed
here, compiled and outside the GIL, gives the same stored bytes: the chunk's data followed by the
checksum as HDF5's ``H5Z_filter_fletcher32`` appends it (little-endian), so the file, and what
every reader checks, is unchanged. Without Numba the writer keeps HDF5's filter.
"""

from __future__ import annotations

import importlib.util

import numpy as np

#: 16-bit words summed between two folds of the sums (as HDF5's H5_checksum_fletcher32)
FOLD_WORDS = 360


def _fletcher32(data: np.ndarray) -> int:
    """Fletcher-32 of the bytes ``data`` (uint8), exactly as HDF5's H5_checksum_fletcher32:
    big-endian 16-bit words, sums folded (end-around carry) after every 360 words, an odd last
    byte as the high half of a word."""
    words = data.size // 2
    sum1 = np.uint32(0)
    sum2 = np.uint32(0)
    i = 0
    while words > 0:
        block = min(words, FOLD_WORDS)
        words -= block
        for _ in range(block):
            sum1 += (np.uint32(data[i]) << np.uint32(8)) | np.uint32(data[i + 1])
            sum2 += sum1
            i += 2
        sum1 = (sum1 & np.uint32(0xFFFF)) + (sum1 >> np.uint32(16))
        sum2 = (sum2 & np.uint32(0xFFFF)) + (sum2 >> np.uint32(16))
    if data.size % 2:
        sum1 += np.uint32(data[i]) << np.uint32(8)
        sum2 += sum1
        sum1 = (sum1 & np.uint32(0xFFFF)) + (sum1 >> np.uint32(16))
        sum2 = (sum2 & np.uint32(0xFFFF)) + (sum2 >> np.uint32(16))
    sum1 = (sum1 & np.uint32(0xFFFF)) + (sum1 >> np.uint32(16))
    sum2 = (sum2 & np.uint32(0xFFFF)) + (sum2 >> np.uint32(16))
    return (sum2 << np.uint32(16)) | sum1


_compiled = None
#: Numba is imported only by a writer that checksums a chunk (readers never need it)
_HAVE_NUMBA = importlib.util.find_spec("numba") is not None


def fletcher32(data) -> int:
    """HDF5's Fletcher-32 of a buffer (any contiguous array or bytes)."""
    global _compiled
    raw = np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    if not _HAVE_NUMBA:
        return int(_fletcher32(raw))
    if _compiled is None:
        import numba

        _compiled = numba.njit(nogil=True, cache=True)(_fletcher32)
    return int(_compiled(raw))


def available() -> bool:
    """Whether chunks can be checksummed here fast enough to bypass HDF5's filter."""
    return _HAVE_NUMBA


def chunk_bytes(values: np.ndarray) -> np.ndarray:
    """The stored bytes (uint8) of a chunk holding ``values`` (already in the file's type and
    layout) under HDF5's Fletcher-32 filter: the data, then its checksum, little-endian."""
    values = np.ascontiguousarray(values)
    raw = values.reshape(-1).view(np.uint8)
    stored = np.empty(raw.size + 4, dtype=np.uint8)
    stored[:raw.size] = raw
    stored[raw.size:] = np.frombuffer(fletcher32(raw).to_bytes(4, "little"), dtype=np.uint8)
    return stored

"""HDF5's Fletcher-32 checksum of a chunk, computed outside HDF5 so a frame's large chunks can be
written whole (``H5Dwrite_chunk``) instead of through HDF5's filter pipeline.

HDF5 computes Fletcher-32 in its filter one 16-bit word at a time under the library's lock: for
a frame of a million particles it costs more than writing the frame. The same checksum computed
here, in NumPy's compiled loops and outside the GIL, gives the same stored bytes: the chunk's data
followed by the checksum as HDF5's ``H5Z_filter_fletcher32`` appends it (little-endian), so the
file, and what every reader checks, is unchanged.

HDF5's two sums are folded with an end-around carry, which keeps each one's value modulo 65535:
of the words w_0 .. w_{n-1}, sum1 = Σ w_k and sum2 = Σ (n - k) w_k, each stored as the number in
1 .. 65535 equal to the sum modulo 65535, or 0 when every word is 0 (:func:`_fletcher32` is the
loop itself, as HDF5 writes it). Since only k modulo 65535 matters in sum2, the words are first
added up column by column in rows of 65535, and the sums taken over those columns.
"""

from __future__ import annotations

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


#: the modulus of HDF5's folded sums, and the width of the rows the words are added up in
MODULUS = 0xFFFF
_COLUMN = np.arange(MODULUS, dtype=np.uint64)


def fletcher32(data) -> int:
    """HDF5's Fletcher-32 of a buffer (any contiguous array or bytes)."""
    raw = np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    if raw.size % 2:  # the odd last byte is the high half of one more word
        raw = np.concatenate([raw, np.zeros(1, dtype=np.uint8)])
    words = raw.view(">u2")
    n = words.size
    whole = n // MODULUS * MODULUS
    if whole:  # column j: the words k = j (mod 65535); a chunk (< 4 GiB) keeps it under 2^31
        columns = words[:whole].reshape(-1, MODULUS).sum(axis=0, dtype=np.uint64)
        columns[:n - whole] += words[whole:]
    else:
        columns = words.astype(np.uint64)
    sum1 = int(columns.sum())
    if sum1 == 0:
        return 0
    sum2 = n * sum1 - int(np.dot(columns, _COLUMN[:columns.size]))  # Σ (n - k) w_k, mod 65535
    return (_folded(sum2) << 16) | _folded(sum1)


def _folded(total: int) -> int:
    """What HDF5's folding leaves of a positive sum: the number in 1 .. 65535 equal to it
    modulo 65535."""
    return 1 + (total - 1) % MODULUS


def available() -> bool:
    """Whether chunks can be checksummed here fast enough to bypass HDF5's filter."""
    return True


def chunk_bytes(values: np.ndarray) -> np.ndarray:
    """The stored bytes (uint8) of a chunk holding ``values`` (already in the file's type and
    layout) under HDF5's Fletcher-32 filter: the data, then its checksum, little-endian."""
    values = np.ascontiguousarray(values)
    raw = values.reshape(-1).view(np.uint8)
    stored = np.empty(raw.size + 4, dtype=np.uint8)
    stored[:raw.size] = raw
    stored[raw.size:] = np.frombuffer(fletcher32(raw).to_bytes(4, "little"), dtype=np.uint8)
    return stored

"""HDF5's Fletcher-32 checksum of a chunk, computed outside HDF5 so a frame's chunks can be
written whole (``H5Dwrite_chunk``) instead of through HDF5's filter pipeline.

HDF5 computes Fletcher-32 in its filter one 16-bit word at a time under the library's lock: for
a frame of a million particles it costs more than writing the frame. The same checksum computed
here with a few NumPy reductions (no compiler, nothing compiled at run time) gives the same
stored bytes: the chunk's data followed by the checksum as HDF5's ``H5Z_filter_fletcher32``
appends it (little-endian), so the file, and what every reader checks, is unchanged.

How (HDF5's ``H5_checksum_fletcher32``): over the big-endian 16-bit words w_0 .. w_{n-1} (an
odd last byte the high half of one more word), ``sum1 += w_i; sum2 += sum1``, both folded
(end-around carry, ``s = (s & 0xffff) + (s >> 16)``) after every 360 words and at the end. The
folds never overflow 32 bits and keep each sum's value modulo 65535, and a fold of a nonzero
value is nonzero, so the two 16-bit results are

    sum1 = sum_i w_i,  sum2 = sum_i (n - i) w_i   (mod 65535, in 1..65535 unless all w are 0)

Two facts make that a few passes of NumPy: 2**16 = 1 (mod 65535), so a word read little-endian,
u = byte-swapped w, has 256 u = w (mod 65535), and the sums of u times 256 are those of w; and
the weights (n - i) mod 65535 repeat every 65535 words, so with the words in rows of 65535 and
c_j the sum of column j, sum1 = sum_j c_j and sum2 = sum_j (n - j) c_j (mod 65535).
"""

from __future__ import annotations

import math
import struct

import numpy as np

#: the modulus of Fletcher-32's folded 16-bit sums
MODULUS = 0xFFFF
#: words from which the rows are :data:`MODULUS` long (below, about the square root of the
#: word count, and the rows' own sums are taken)
LONG_ROWS_FROM = 32 * MODULUS
#: rows summed into one 32-bit column sum: at most 65536 words of at most 65535 each
ROWS_PER_PASS = 1 << 16
_COLUMN = np.arange(MODULUS, dtype=np.int64)  # j, a word's column in its row
#: words up to which the weights n - i are taken whole (a small chunk: the fewest NumPy
#: calls); sum2 then stays below 65535 * n**2 / 2 < 2**43 in int64
SHORT_WORDS = 1 << 14
_SHORT_WEIGHTS = np.arange(SHORT_WORDS, 0, -1, dtype=np.int64)  # n .. 1: the last n of them


def _fold(sums: np.ndarray) -> np.ndarray:
    """Fletcher's end-around carry on uint32 sums, in place: the same value modulo 65535."""
    high = sums >> 16
    sums &= 0xFFFF
    sums += high
    return sums


def _sums(words: np.ndarray, row: int, rows: int, axis: int) -> np.ndarray:
    """Sums of the words laid out in ``rows`` rows of ``row`` (the last one partial) along
    ``axis`` (0: one per column, 1: one per row), folded (uint32, int64 for the caller)."""
    full = words.size // row
    table = words[:full * row].reshape(full, row)
    sums = np.zeros(row if axis == 0 else rows, dtype=np.uint32)
    step = ROWS_PER_PASS if axis == 0 else full  # a row's sum: at most 65535 words
    for first in range(0, full, step):
        part = np.add.reduce(table[first:first + step], axis=axis, dtype=np.uint32)
        if axis == 0:
            sums += _fold(part)
            _fold(sums)
        else:
            sums[:full] = part
    tail = words[full * row:]
    if axis == 0:
        sums[:tail.size] += tail
    elif tail.size:
        sums[full] = np.add.reduce(tail, dtype=np.uint32)
    return _fold(sums).astype(np.int64)


def fletcher32(data) -> int:
    """HDF5's Fletcher-32 of a buffer (any contiguous array or bytes)."""
    raw = np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    if raw.size % 2:  # the odd last byte: the high half of a last word
        raw = np.concatenate([raw, np.zeros(1, dtype=np.uint8)])
    words = raw.view("<u2")  # each the byte swap u of HDF5's big-endian w: 256 u = w
    n = words.size
    if n <= SHORT_WORDS:
        sum1 = int(words.sum(dtype=np.uint64))
        sum2 = int(np.dot(words.astype(np.int64), _SHORT_WEIGHTS[SHORT_WORDS - n:]))
        return _result(sum1, sum2)
    # word i = b L + j in row b, column j: weight n - i = (n - b L) - j
    row = MODULUS if n >= LONG_ROWS_FROM else max(1, math.isqrt(n))
    rows = -(-n // row)
    columns = _sums(words, row, rows, axis=0)
    sum1 = int(columns.sum())
    if sum1 == 0:
        return 0
    if row == MODULUS:  # n - b L = n (mod 65535) in every row
        by_row = n % MODULUS * (sum1 % MODULUS)
    else:
        row_weights = (n - row * np.arange(rows, dtype=np.int64)) % MODULUS
        by_row = int(np.dot(_sums(words, row, rows, axis=1), row_weights))
    return _result(sum1, by_row - int(np.dot(columns, _COLUMN[:row])))


def _result(sum1: int, sum2: int) -> int:
    """The checksum of little-endian words u with these sums (``sum1`` 0 only if every word
    is 0; either may be unreduced)."""
    if sum1 == 0:
        return 0  # all words zero: both sums stay 0 (no fold makes 0 of anything else)
    sum1, sum2 = sum1 * 256 % MODULUS, sum2 % MODULUS * 256 % MODULUS
    return ((sum2 or MODULUS) << 16) | (sum1 or MODULUS)


#: words up to which :func:`word_sums` adds in Python (fewer calls than NumPy's)
PYTHON_WORDS = 64


def word_sums(data, first: int, total: int) -> tuple[int, int]:
    """What the bytes ``data`` (an even count), lying from 16-bit word ``first`` of a buffer
    of ``total`` words, contribute to its Fletcher-32: the sum of their little-endian words
    u_i, and the sum of (total - i) u_i over their places i in the buffer (exact integers).
    The contributions of a buffer's parts add up to the whole's (:func:`from_sums`), so a
    chunk rewritten a row at a time is checksummed from its rows' changes alone."""
    raw = memoryview(data).cast("B")
    count = len(raw) // 2
    if count <= PYTHON_WORDS:
        words = struct.unpack_from(f"<{count}H", raw)
        weight = total - first
        return sum(words), sum((weight - i) * word for i, word in enumerate(words) if word)
    words = np.frombuffer(raw, dtype="<u2", count=count).astype(np.int64)
    weights = total - first - np.arange(count, dtype=np.int64)  # exact: total below 2**23
    return int(words.sum()), int(np.dot(words, weights))


def from_sums(sum1: int, sum2: int) -> int:
    """The Fletcher-32 of a buffer whose :func:`word_sums` (added over its parts) are these."""
    return _result(sum1, sum2)


def chunk_bytes(values: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The stored bytes (uint8) of a chunk holding ``values`` (already in the file's type and
    layout) under HDF5's Fletcher-32 filter: the data, then its checksum, little-endian.
    ``out``: a buffer of that size to hold them (reused from chunk to chunk, it spares a
    writer a fresh allocation of a frame's size for every chunk)."""
    values = np.ascontiguousarray(values)
    raw = values.reshape(-1).view(np.uint8)
    stored = np.empty(raw.size + 4, dtype=np.uint8) if out is None else out
    stored[:raw.size] = raw
    struct.pack_into("<I", stored, raw.size, fletcher32(stored[:raw.size]))
    return stored

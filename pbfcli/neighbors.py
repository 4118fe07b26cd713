"""Neighbour search on the CPU: SciPy's cKDTree, pairs as an upper-triangular CSR matrix.

Each unordered pair {i, j} with ``|p_i - p_j| <= h`` is stored once, as (i, j) with i < j,
sorted by (i, j) so that the order (and with it every sum) is deterministic. Neighbour sums over
both directions become two sparse matrix-vector products in compiled code: ``U @ x`` for the
pairs where a particle is the first index, ``U.T @ x`` for those where it is the second
(DESIGN §8's lead). There is no capacity and so nothing to overflow.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csc_matrix, csr_matrix
from scipy.spatial import cKDTree


class NeighborPairs:
    """The unordered neighbour pairs of one step, with fast symmetric sums over them."""

    def __init__(self, positions: np.ndarray, radius: float):
        self.n = len(positions)
        tree = cKDTree(np.asarray(positions, dtype=np.float64))
        pairs = tree.query_pairs(radius, output_type="ndarray")
        if len(pairs):
            order = np.lexsort((pairs[:, 1], pairs[:, 0]))
            pairs = pairs[order]
        index = np.int64 if self.n * 40 > np.iinfo(np.int32).max else np.int32
        self.first = np.ascontiguousarray(pairs[:, 0], dtype=index)
        self.second = np.ascontiguousarray(pairs[:, 1], dtype=index)
        self.indptr = np.zeros(self.n + 1, dtype=index)
        np.cumsum(np.bincount(self.first, minlength=self.n), out=self.indptr[1:])
        self._ones: dict[np.dtype, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.first)

    def _matrices(self, data: np.ndarray) -> tuple[csr_matrix, csc_matrix]:
        shape = (self.n, self.n)
        upper = csr_matrix((data, self.second, self.indptr), shape=shape, copy=False)
        lower = csc_matrix((data, self.second, self.indptr), shape=shape, copy=False)  # U^T
        return upper, lower

    def _vector(self, x: np.ndarray | None, dtype: np.dtype) -> np.ndarray:
        if x is not None:
            return x
        if dtype not in self._ones:
            self._ones[dtype] = np.ones(self.n, dtype=dtype)
        return self._ones[dtype]

    def symmetric_sum(self, data: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """out_i = sum over neighbours j of a_ij x_j for a symmetric pair quantity a_ij = a_ji."""
        if not len(self):
            return np.zeros(self.n, dtype=data.dtype)
        upper, lower = self._matrices(data)
        x = self._vector(x, data.dtype)
        return upper @ x + lower @ x

    def antisymmetric_sum(self, data: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """out_i = sum over neighbours j of a_ij x_j for a_ij = -a_ji (data holds a_ij, i < j)."""
        if not len(self):
            return np.zeros(self.n, dtype=data.dtype)
        upper, lower = self._matrices(data)
        x = self._vector(x, data.dtype)
        return upper @ x - lower @ x

    def neighbor_sets(self) -> list[set[int]]:
        """Each particle's neighbours as a set (for tests; O(pairs) Python objects)."""
        sets: list[set[int]] = [set() for _ in range(self.n)]
        for i, j in zip(self.first.tolist(), self.second.tolist()):
            sets[i].add(j)
            sets[j].add(i)
        return sets

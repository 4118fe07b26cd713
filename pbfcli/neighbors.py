"""Neighbour search on the CPU: SciPy's cKDTree, pairs as an upper-triangular CSR matrix.

Each unordered pair {i, j} with ``|p_i - p_j| <= h`` is stored once, as (i, j) with i < j,
sorted by (i, j) so that the order (and with it every sum) is deterministic. Neighbour sums over
both directions become two sparse matrix-vector products in compiled code: ``U @ x`` for the
pairs where a particle is the first index, ``U.T @ x`` for those where it is the second
(docs/design.md §8). There is no capacity and so nothing to overflow.
"""

from __future__ import annotations

import numpy as np


class NeighborPairs:
    """The unordered neighbour pairs of one step, with fast symmetric sums over them."""

    def __init__(self, positions: np.ndarray, radius: float):
        # SciPy loads with the first search: the GPU path imports the NumPy backend's geometry
        # (lattice.obstacle_sdf) but never searches on the CPU
        from scipy.sparse import csr_matrix
        from scipy.spatial import cKDTree

        self.n = len(positions)
        tree = cKDTree(np.asarray(positions, dtype=np.float64), balanced_tree=False,
                       compact_nodes=False)
        pairs = tree.query_pairs(radius, output_type="ndarray")
        # Sort by (i, j) through one int64 key: deterministic, and several times faster than
        # lexsort. The pair set itself does not depend on the tree's traversal order.
        key = np.sort(pairs[:, 0].astype(np.int64) * self.n + pairs[:, 1])
        index = np.int64 if self.n > np.iinfo(np.int32).max // 64 else np.int32
        self.first = (key // self.n).astype(index)
        self.second = (key % self.n).astype(index)
        self.indptr = np.zeros(self.n + 1, dtype=index)
        np.cumsum(np.bincount(self.first, minlength=self.n), out=self.indptr[1:])
        self._ones: dict[np.dtype, np.ndarray] = {}
        # U (rows = first index) and its transpose, built once: a sum only swaps in its data
        self._upper = csr_matrix((np.zeros(len(self.second)), self.second, self.indptr),
                                 shape=(self.n, self.n))
        self._lower = self._upper.T

    def __len__(self) -> int:
        return len(self.first)

    def _vector(self, x: np.ndarray | None, dtype: np.dtype) -> np.ndarray:
        if x is not None:
            return np.ascontiguousarray(x, dtype=dtype)
        if dtype not in self._ones:
            self._ones[dtype] = np.ones(self.n, dtype=dtype)
        return self._ones[dtype]

    def _upper_lower(self, data: np.ndarray, x: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(U @ x, U.T @ x) for the pair matrix U with entries data (one per pair i < j)."""
        data = np.ascontiguousarray(data)
        x = self._vector(x, data.dtype)
        self._upper.data = self._lower.data = data
        return self._upper @ x, self._lower @ x

    def symmetric_sum(self, data: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """out_i = sum over neighbours j of a_ij x_j for a symmetric pair quantity a_ij = a_ji."""
        upper, lower = self._upper_lower(data, x)
        return upper + lower

    def antisymmetric_sum(self, data: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """out_i = sum over neighbours j of a_ij x_j for a_ij = -a_ji (data holds a_ij, i < j)."""
        upper, lower = self._upper_lower(data, x)
        return upper - lower

    def neighbor_sets(self) -> list[set[int]]:
        """Each particle's neighbours as a set (for tests; O(pairs) Python objects)."""
        sets: list[set[int]] = [set() for _ in range(self.n)]
        for i, j in zip(self.first.tolist(), self.second.tolist()):
            sets[i].add(j)
            sets[j].add(i)
        return sets

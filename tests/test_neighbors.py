"""Neighbour sets against an O(N^2) brute force."""

import numpy as np
import pytest

from pbfcli.neighbors import NeighborPairs


def brute_force(points: np.ndarray, radius: float) -> list[set[int]]:
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    close = (d <= radius) & ~np.eye(len(points), dtype=bool)
    return [set(np.flatnonzero(row).tolist()) for row in close]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_cloud_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 1, size=(400, 3))
    assert NeighborPairs(points, 0.15).neighbor_sets() == brute_force(points, 0.15)


def test_coincident_points_are_neighbours():
    rng = np.random.default_rng(3)
    points = rng.uniform(0, 1, size=(100, 3))
    points = np.concatenate([points, points[:20], points[:5]])
    sets = NeighborPairs(points, 0.2).neighbor_sets()
    assert sets == brute_force(points, 0.2)
    assert 100 in sets[0] and 120 in sets[0]


def test_every_particle_in_one_cell():
    rng = np.random.default_rng(4)
    points = rng.uniform(0, 0.01, size=(300, 3))  # all within one cell of size 0.1
    pairs = NeighborPairs(points, 0.1)
    assert len(pairs) == 300 * 299 // 2  # nothing truncated
    assert pairs.neighbor_sets() == brute_force(points, 0.1)


def test_pairs_are_sorted_and_deterministic():
    rng = np.random.default_rng(5)
    points = rng.uniform(0, 1, size=(500, 3))
    a, b = NeighborPairs(points, 0.12), NeighborPairs(points, 0.12)
    assert np.array_equal(a.first, b.first) and np.array_equal(a.second, b.second)
    key = a.first.astype(np.int64) * len(points) + a.second
    assert np.all(np.diff(key) > 0) and np.all(a.first < a.second)


def test_symmetric_and_antisymmetric_sums_match_dense():
    rng = np.random.default_rng(6)
    points = rng.uniform(0, 1, size=(200, 3))
    pairs = NeighborPairs(points, 0.2)
    data = rng.normal(size=len(pairs))
    x = rng.normal(size=200)
    dense = np.zeros((200, 200))
    dense[pairs.first, pairs.second] = data
    np.testing.assert_allclose(pairs.symmetric_sum(data, x), (dense + dense.T) @ x, atol=1e-12)
    np.testing.assert_allclose(pairs.antisymmetric_sum(data, x), (dense - dense.T) @ x,
                               atol=1e-12)

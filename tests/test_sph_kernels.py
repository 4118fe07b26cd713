"""K1 poly6 and K2 spiky gradient, as the solver evaluates them."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from pbfcli.backends.numpy_backend import PairKernels
from pbfcli.neighbors import NeighborPairs
from pbfcli.params import POLY6, poly6
from pbfcli.scene import loads_scene
from pbfcli.params import SimParams
from tests.conftest import small_scene_text

H = 0.1


def params_with_h(h=H):
    scene = loads_scene(small_scene_text(), overrides=[f"fluid.spacing={h / 2}"])
    return SimParams.from_scene(scene)


def pair_kernels(points: np.ndarray, params) -> PairKernels:
    pairs = NeighborPairs(points, params.h * 10)  # every pair, also those beyond h
    return PairKernels(params, pairs, np.ascontiguousarray(points.T)), pairs


def test_poly6_integrates_to_one():
    total, _ = quad(lambda r: 4 * math.pi * r * r * poly6(r, H), 0, H)
    assert total == pytest.approx(1.0, rel=1e-12)


def test_poly6_zero_outside_support_and_peak_at_origin():
    assert poly6(H, H) == 0.0
    assert poly6(1.5 * H, H) == 0.0
    assert poly6(0.0, H) == pytest.approx(POLY6 / H**9 * H**6)


def spiky(r, h):
    return np.where(r <= h, 15.0 / (math.pi * h**6) * (h - r) ** 3, 0.0)


def test_spiky_gradient_matches_finite_difference():
    params = params_with_h()
    rng = np.random.default_rng(1)
    offsets = rng.uniform(-0.06, 0.06, size=(40, 3))
    offsets = offsets[np.linalg.norm(offsets, axis=1) < 0.95 * params.h]
    for d in offsets:
        points = np.array([d, [0.0, 0.0, 0.0]])  # pair (0, 1): r = p0 - p1 = d
        k, _ = pair_kernels(points, params)
        step = 1e-7
        fd = [(spiky(np.linalg.norm(d + e), params.h) - spiky(np.linalg.norm(d - e), params.h))
              / (2 * step) for e in np.eye(3) * step]
        np.testing.assert_allclose(k.grad[:, 0], fd, rtol=1e-6, atol=1e-6)


def test_spiky_gradient_is_that_of_a_kernel_of_unit_integral():
    """K2's constant makes grad W the gradient of a kernel that integrates to 1: with W(h) = 0,
    integrating by parts gives int_0^h 4 pi r^2 W dr = -int_0^h (4 pi / 3) r^3 W'(r) dr, W'(r) the
    radial component of the solver's gradient (its magnitude is not checked anywhere else)."""
    params = params_with_h()
    h = params.h
    nodes, weights = np.polynomial.legendre.leggauss(8)  # exact for the degree-5 integrand
    radii, weights = 0.5 * h * (nodes + 1), 0.5 * h * weights
    rng = np.random.default_rng(2)
    directions = rng.normal(size=(len(radii), 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = np.vstack([np.zeros(3), radii[:, None] * directions])
    k, pairs = pair_kernels(points, params)
    pair_list = list(zip(pairs.first.tolist(), pairs.second.tolist()))
    radial = []
    for i in range(1, len(points)):
        idx = pair_list.index((0, i))
        d = k.d[:, idx]
        radial.append(k.grad[:, idx] @ d / np.linalg.norm(d))  # W'(r), r = |p_0 - p_i|
    total = -np.sum(weights * 4 * np.pi / 3 * radii**3 * np.array(radial))
    assert total == pytest.approx(1.0, rel=1e-12)


def test_kernels_exactly_zero_beyond_h_and_gradient_zero_at_coincidence():
    params = params_with_h()
    h = params.h
    points = np.array([[0, 0, 0], [0, 0, 0], [h, 0, 0], [0, 1.5 * h, 0]], dtype=np.float64)
    k, pairs = pair_kernels(points, params)
    pair_list = list(zip(pairs.first.tolist(), pairs.second.tolist()))
    coincident = pair_list.index((0, 1))
    assert np.all(k.grad[:, coincident] == 0.0)
    assert k.w[coincident] == pytest.approx(params.poly6_coeff * h**6)
    for far in [(0, 2), (1, 2), (0, 3), (2, 3)]:
        idx = pair_list.index(far)
        assert k.w[idx] == 0.0
        assert np.all(k.grad[:, idx] == 0.0)
    assert np.isfinite(k.grad).all()

"""The initial lattice: made in chunks (or written in place) with the values of one pass."""

from __future__ import annotations

import numpy as np
import pytest

import pbfcli.lattice as lattice
from pbfcli.params import SimParams
from pbfcli.scene import loads_scene

BLOCKS = """
[fluid]
spacing = 0.02
[[fluid.block]]
min = [0.01, 0.0, 0.0]
max = [0.3, 0.31, 0.3]
velocity = [0.5, 0.0, -0.25]
[[fluid.block]]
min = [0.4, 0.0, 0.0]
max = [0.6, 0.2, 0.3]
[domain]
min = [-0.1, -0.05, 0.0]
max = [1.0, 1.0, 1.0]
"""


def _one_pass(scene, params):
    """The lattice as one float64 array of every block, minus the origin."""
    s, origin = params.spacing, np.asarray(params.origin)
    xs, vs = [], []
    for block in scene.get("fluid.block"):
        axes = [lattice._block_axis(a, b, s) for a, b in zip(block["min"], block["max"])]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        xs.append(grid - origin)
        vs.append(np.broadcast_to(np.asarray(block["velocity"], float), grid.shape))
    return np.concatenate(xs), np.concatenate(vs)


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("extra", ["", "[simulation]\nseed = 4\n",
                                   "[[obstacle]]\ntype = \"sphere\"\ncenter = [0.1, 0.1, 0.1]\n"
                                   "radius = 0.05\n"], ids=["in-place", "jittered", "obstacle"])
def test_chunks_give_the_lattice_of_one_pass(monkeypatch, precision, extra):
    monkeypatch.setattr(lattice, "CHUNK_SITES", 300)  # many chunks and slabs
    scene = loads_scene(BLOCKS + extra, overrides=[f"simulation.precision={precision}"])
    params = SimParams.from_scene(scene)
    x, v = lattice.initial_particles(scene, params)
    assert x.dtype == v.dtype == np.dtype(precision)
    want_x, want_v = _one_pass(scene, params)
    if "seed" in extra:  # one jitter stream over the sites in order, whatever the chunks
        monkeypatch.setattr(lattice, "CHUNK_SITES", 1 << 22)
        np.testing.assert_array_equal(lattice.initial_particles(scene, params)[0], x)
        return
    if params.obstacles:
        outside = lattice.obstacle_sdf(params.obstacles[0], want_x) >= 0.0
        assert not outside.all()
        want_x, want_v = want_x[outside], want_v[outside]
    np.testing.assert_array_equal(x, want_x.astype(precision))
    np.testing.assert_array_equal(v, want_v.astype(precision))

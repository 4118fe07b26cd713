"""The dam-break front against Martin & Moyce (1952), at a resolution CI can afford."""

import numpy as np

from pbfcli.martin_moyce import MARTIN_MOYCE_T, MARTIN_MOYCE_Z, simulate_dam_break_front
from tests.conftest import CONFIGS

# Why 15 %: at spacing 0.05 the column is 6 particles wide, so the lattice's front starts half a
# spacing (8 % of a) behind the column's edge at T = 0; the laboratory points are read off a
# printed figure (about 2 % of Z); and the lab's gate took time to clear, which makes the
# measured front lag early on while the simulation releases the column at once. Measured here:
# at most 4 % at spacing 0.05 and 7 % at 0.03 (docs/accuracy.md).
BOUND = 0.15


def test_lab_data_is_the_published_series():
    assert len(MARTIN_MOYCE_T) == len(MARTIN_MOYCE_Z) == 15
    assert np.all(np.diff(MARTIN_MOYCE_T) > 0) and np.all(np.diff(MARTIN_MOYCE_Z) > 0)


def test_surge_front_follows_martin_and_moyce():
    comparison = simulate_dam_break_front(str(CONFIGS / "dam_break.toml"), [
        "simulation.backend=cpu", "fluid.spacing=0.05", "simulation.duration=0.5"])
    assert len(comparison.T) >= 5  # T from 0.8 to 4: the front's whole run along the tank
    assert np.all(np.diff(comparison.Z_sim) > 0)  # the front advances
    assert np.abs(comparison.relative_error).max() < BOUND, comparison.table()

"""A backend is called what users ask for: its module, its class and its ``name`` are the
``--backend`` word that resolve_backend_name answers with (numpy, cpu, gpu)."""

from __future__ import annotations

import importlib

import pytest

from pbfcli import Simulation, load_scene
from pbfcli.backends import BACKEND_NAMES, resolve_backend_name


@pytest.mark.parametrize("name, class_name", [("numpy", "NumpyBackend"), ("cpu", "CpuBackend"),
                                              ("gpu", "GpuBackend")])
def test_each_backend_s_module_and_class_carry_its_name(name, class_name):
    module = importlib.import_module(f"pbfcli.backends.{name}_backend")
    assert getattr(module, class_name).name == name
    assert name in BACKEND_NAMES


def test_the_backend_a_simulation_builds_has_the_name_it_resolved_to(scene_file):
    sim = Simulation(load_scene(scene_file({"simulation.steps": 1})), backend="numpy")
    assert sim.backend_name == resolve_backend_name("numpy")[0] == "numpy"
    assert sim.backend.name == sim.backend_name

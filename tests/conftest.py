"""Shared test helpers: small scenes, trajectories and a CLI runner."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

SMALL_BLOCK = """
[simulation]
steps = {steps}
dt = 0.004
iterations = {iterations}
precision = "{precision}"
backend = "cpu"

[fluid]
spacing = 0.05

[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.3, 0.3]

[domain]
max = [0.6, 0.6, 0.3]

[output]
fps = 125
"""


def small_scene_text(steps: int = 10, iterations: int = 4, precision: str = "float64") -> str:
    return SMALL_BLOCK.format(steps=steps, iterations=iterations, precision=precision)


@pytest.fixture
def small_scene_text_factory():
    return small_scene_text


@pytest.fixture
def cli():
    """Invoke the pbf CLI in-process; returns click's Result (exit_code, stdout, stderr)."""
    from click.testing import CliRunner

    from pbfcli.cli import main

    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(main, [str(a) for a in args], catch_exceptions=False)

    return invoke

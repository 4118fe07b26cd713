"""pbf: Position Based Fluids (Macklin & Müller 2013) on the GPU and the CPU.

The Python API under the ``pbf`` command::

    from pbfcli import load_scene, Simulation, run_scene, Trajectory
    scene = load_scene("configs/dam_break.toml", overrides=["fluid.spacing=0.05"])
    sim = Simulation(scene, backend="cpu")
    sim.advance(10)
    print(sim.metrics())
"""

__version__ = "0.1.0"

from .scene import Scene, load_scene, loads_scene  # noqa: E402
from .simulation import Simulation  # noqa: E402
from .run import RunSummary, run_scene  # noqa: E402
from .trajectory import Trajectory  # noqa: E402

__all__ = ["Scene", "Simulation", "Trajectory", "RunSummary", "load_scene", "loads_scene",
           "run_scene", "__version__"]

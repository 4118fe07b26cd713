"""pbf: Position Based Fluids (Macklin & Müller 2013) on the GPU and the CPU.

The Python API under the ``pbf`` command::

    from pbfcli import load_scene, Simulation, run_scene, Trajectory
    scene = load_scene("configs/dam_break.toml", overrides=["fluid.spacing=0.05"])
    sim = Simulation(scene, backend="cpu")
    sim.advance(10)
    print(sim.metrics())
"""

__version__ = "0.1.0"

# Imported when first used (PEP 562), so that ``pbf`` starts, and takes over its signals, before
# NumPy and h5py load.
_API = {"Scene": "scene", "load_scene": "scene", "loads_scene": "scene",
        "Simulation": "simulation", "RunSummary": "run", "run_scene": "run",
        "Trajectory": "trajectory"}

__all__ = ["Scene", "Simulation", "Trajectory", "RunSummary", "load_scene", "loads_scene",
           "run_scene", "__version__"]


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'pbfcli' has no attribute {name!r}")
    import importlib
    value = getattr(importlib.import_module(f".{_API[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))

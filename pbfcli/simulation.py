"""Simulation: particle state on a backend plus a step that reads like Algorithm 1."""

from __future__ import annotations

import numpy as np

from .backends import create_backend, resolve_backend_name
from .emitters import initial_particles
from .metrics import FrameMetrics, frame_metrics
from .params import SimParams
from .scene import Scene


class Simulation:
    """One PBF simulation of a scene on one backend (``"auto"``, ``"gpu"`` or ``"cpu"``)."""

    def __init__(self, scene: Scene, backend: str | None = None,
                 params: SimParams | None = None):
        self.scene = scene
        self.params = params or SimParams.from_scene(scene)
        self.backend_name, self.backend_reason = resolve_backend_name(
            backend or scene.get("simulation.backend"))
        positions, velocities = initial_particles(scene, self.params, self.backend_name)
        self.n_particles = len(positions)
        self.backend = create_backend(self.backend_name, self.params, self.n_particles)
        self.backend.set_state(positions, velocities)
        self.step_count = 0
        self.time = 0.0  # simulated seconds (kept apart from steps: dt may vary, see "auto")
        # Strategy chosen once: the optional terms are resolved here, not in the hot loop.
        self._vorticity = self.params.vorticity_epsilon is not None
        self._viscosity = self.params.xsph is not None

    def step(self) -> None:
        """One PBF solver step (Macklin & Müller 2013, Algorithm 1)."""
        b = self.backend
        b.predict()  # v += dt f_ext; p = x + dt v
        b.find_neighbors()  # neighbours of p, fixed for the step
        for _ in range(self.params.iterations):
            b.compute_lambda()  # E1-E4
            b.apply_delta()  # E5-E6, collision response, p += dp
        if not self.params.iterations:
            b.enforce_boundaries()  # no solve, but the walls still hold
        b.update_velocity()  # v = (p - x) / dt
        if self._vorticity:
            b.apply_vorticity()  # E7
        if self._viscosity:
            b.apply_viscosity()  # E8
        b.commit_positions()  # x = p

    def advance_frame(self) -> None:
        """Run the solver steps of one output frame interval."""
        self.advance(self.params.steps_per_frame)

    def advance(self, steps: int) -> None:
        """Run ``steps`` solver steps (a GPU backend may replay them as one graph)."""
        if steps > 0:
            self.backend.run_steps(steps, self.step)
            self.step_count += steps
            self.time += steps * self.backend.params.dt

    def set_state(self, positions: np.ndarray, velocities: np.ndarray, step: int = 0,
                  time: float | None = None) -> None:
        """Replace the particle state (solver coordinates), e.g. to resume a run."""
        self.backend.set_state(positions, velocities)
        self.step_count = int(step)
        self.time = float(time) if time is not None else step * self.params.dt

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions, velocities) on the host, solver coordinates (origin = domain.min)."""
        return self.backend.get_state()

    def world_positions(self) -> np.ndarray:
        """Positions in the scene's coordinates (float64)."""
        x, _ = self.state()
        return x.astype(np.float64) + np.asarray(self.params.origin)

    def metrics(self, density: np.ndarray | None = None,
                state: tuple[np.ndarray, np.ndarray] | None = None) -> FrameMetrics:
        """Density error, energies, particles outside the domain, of the current state."""
        x, v = state if state is not None else self.state()
        rho = density if density is not None else self.backend.frame_density()
        return frame_metrics(self.params, self.step_count, x, v, rho, time=self.time)

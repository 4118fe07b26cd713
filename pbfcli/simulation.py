"""Simulation: particle state on a backend plus a step that reads like Algorithm 1."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .backends import create_backend, resolve_backend_name
from .lattice import initial_particles
from .metrics import FrameMetrics, frame_metrics
from .errors import SceneError
from .inflow import Inflow, emitted_capacity
from .memory import check_capacity_memory
from .params import SimParams
from .scene import Scene


@dataclass
class Setup:
    """What a simulation starts from, derived and checked before its backend is built: the
    backend that runs it, the initial particles (obstacles and sinks have taken theirs) and
    the capacity. :func:`prepare` makes it; a :class:`Simulation` is built from one."""

    params: SimParams
    backend_name: str
    backend_reason: str
    positions: np.ndarray
    velocities: np.ndarray
    capacity: int  # the most particles the run holds (the initial count without inflow)
    inflow: Inflow | None  # emitters and sinks; None without them

    @property
    def n_particles(self) -> int:
        """The particles of the first frame."""
        return len(self.positions)


def prepare(scene: Scene, backend: str | None = None, params: SimParams | None = None) -> Setup:
    """Resolve the backend, place the initial particles and fix the capacity, refusing what
    cannot run (one line, exit 2) before any backend is built."""
    params = params or SimParams.from_scene(scene)
    backend_name, backend_reason = resolve_backend_name(
        backend or scene.get("simulation.backend"), params)
    positions, velocities = initial_particles(scene, params, backend_name)
    # inflow and outflow: the count changes between steps, up to a capacity fixed here
    inflow: Inflow | None = None
    capacity = len(positions)
    if params.varying_count:
        capacity = emitted_capacity(params, len(positions))
        if capacity < len(positions):
            raise SceneError("simulation.capacity", capacity, "at least the initial "
                             f"fluid's {len(positions):,} particles", scene.source)
        if backend_name != "gpu":  # the GPU backend checks its own memory
            check_capacity_memory(scene, capacity, backend_name)
        inflow = Inflow(params, capacity)
        # fluid placed inside a sink is gone before the first frame (nothing is emitted yet)
        kept = inflow.apply(positions, velocities, 0.0, 0.0)
        if kept is not None:
            positions, velocities = kept
    return Setup(params, backend_name, backend_reason, positions, velocities, capacity, inflow)


class Simulation:
    """One PBF simulation of a scene on one backend (``"auto"``, ``"gpu"`` or ``"cpu"``)."""

    def __init__(self, scene: Scene, backend: str | None = None,
                 params: SimParams | None = None, backend_options: dict | None = None,
                 setup: Setup | None = None):
        """``backend_options`` go to the backend as keywords (the GPU backend's ``lanes``);
        ``setup``: what :func:`prepare` made for this scene (made here if None; used once)."""
        self.scene = scene
        setup = setup or prepare(scene, backend, params)
        params = setup.params
        self.backend_name, self.backend_reason = setup.backend_name, setup.backend_reason
        positions, velocities = setup.positions, setup.velocities
        self.n_particles = setup.n_particles
        self.inflow, self.capacity = setup.inflow, setup.capacity
        options = dict(backend_options or {})
        if self.inflow is not None:  # a GPU allocates for the capacity once
            options["capacity"] = self.capacity
        self.backend = create_backend(self.backend_name, params, self.n_particles, **options)
        self.backend.set_state(positions, velocities)
        self.step_count = 0
        self.time = 0.0  # simulated seconds (kept apart from steps: dt may vary, see "auto")
        # Strategy chosen once: the optional terms are resolved here, not in the hot loop.
        self._vorticity = self.params.vorticity_epsilon is not None
        self._viscosity = self.params.xsph is not None
        self._adaptive = self.params.target_density_error is not None
        solver = self.params.solver
        self._chebyshev = solver is not None and solver.chebyshev
        self._warm_start = solver is not None and solver.warm_start
        self._moving = self.params.moving
        self.iterations_used: list[int] = []  # per step, since the last frame (adaptive solve)
        self._fit_time_step()  # dt = "auto": frame 0 and the first step see the initial speeds

    @property
    def params(self) -> SimParams:
        """The parameters the backend steps with: the one place the step's dt lives (under
        dt = "auto", the step the last frame took; ``frame_dt`` is the fixed frame interval)."""
        return self.backend.params

    def step(self) -> None:
        """One PBF solver step (Macklin & Müller 2013, Algorithm 1). Emitters and sinks act
        between steps, in :meth:`advance`."""
        b = self.backend
        if self._moving:
            b.move_boundaries()  # obstacle poses and velocities at the step's end (motion)
        b.predict()  # v += dt f_ext; p = x + dt v
        b.find_neighbors()  # neighbours of p, fixed for the step
        if self._warm_start:
            b.warm_start()  # p += Δp of the previous step's summed lambda (pbfcli.solver)
        iterations = self._solve_adaptive() if self._adaptive else self._solve_fixed()
        if not iterations:
            b.enforce_boundaries()  # no solve, but the walls still hold
        b.update_velocity()  # v = (p - x) / dt
        if self._vorticity:
            b.apply_vorticity()  # E7
        if self._viscosity:
            b.apply_viscosity()  # E8
        b.commit_positions()  # x = p

    def _solve_fixed(self) -> int:
        b = self.backend
        for k in range(self.params.iterations):
            b.compute_lambda()  # E1-E4
            if self._chebyshev:
                b.solver_check(k)  # Chebyshev weight, divergence safeguard (pbfcli.solver)
            b.apply_delta()  # E5-E6, collision response, p += dp (scaled, accelerated)
        return self.params.iterations

    def _solve_adaptive(self) -> int:
        """Iterate until the average density error is under target (at most max_iterations)."""
        b, target = self.backend, self.params.target_density_error
        used = 0
        while used < self.params.max_iterations:
            b.compute_lambda()
            if b.density_error() <= target:
                break
            if self._chebyshev:
                b.solver_check(used)
            b.apply_delta()
            used += 1
        self.iterations_used.append(used)
        return used

    def advance_frame(self) -> None:
        """Run the solver steps of one output frame interval (CFL-limited for dt = "auto")."""
        if self.params.cfl is None:
            self.advance(self.params.steps_per_frame)
            return
        self.advance(self._fit_time_step())

    def _fit_time_step(self) -> int | None:
        """dt = "auto": set the step for the next frame interval from the fastest particle now
        (SimParams.auto_steps) and return the interval's step count; None for a fixed dt."""
        if self.params.cfl is None:
            return None
        steps = self.params.auto_steps(self.backend.max_speed())
        self.backend.set_time_step(self.params.frame_dt / steps)
        return steps

    def advance(self, steps: int) -> None:
        """Run ``steps`` solver steps (a GPU backend may replay them as one graph)."""
        if steps <= 0:
            return
        if self._moving:  # the steps' times, a pure function of the interval's start
            self.backend.schedule_motion(self.time, self.params.dt, steps)
        if self.inflow is not None:  # the count may change after any step: one at a time
            for i in range(steps):
                self.step()
                self._exchange(self.time + i * self.params.dt,
                               self.time + (i + 1) * self.params.dt)
        elif self._adaptive:  # decisions on the host between iterations: nothing to capture
            for _ in range(steps):
                self.step()
        else:
            self.backend.run_steps(steps, self.step)
        self.step_count += steps
        self.time += steps * self.params.dt

    def _exchange(self, t0: float, t1: float) -> None:
        """Sinks remove, emitters add (pbfcli.inflow) after the step from t0 to t1: on a
        backend that does it on its device there; elsewhere the state comes to the host only
        for a step that needs it."""
        particles = self.backend.inflow_particles()
        if particles is not None:
            self.inflow.exchange(particles, t0, t1)
            self.n_particles = self.backend.n
            return
        if not self.inflow.needs_state(t0, t1):
            nothing = np.zeros((0, 3), dtype=self.params.dtype)
            self.inflow.apply(nothing, nothing, t0, t1)  # the phases advance, nothing is due
            return
        x, v = self.backend.get_state()
        changed = self.inflow.apply(x, v, t0, t1)
        if changed is not None:
            self._load(*changed)

    def _load(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        """A state of any count up to the capacity into the backend."""
        if len(positions) != self.backend.n:
            self.backend.resize(len(positions))
        self.backend.set_state(positions, velocities)
        self.n_particles = len(positions)

    def mean_iterations(self) -> float:
        """Iterations per step since the last call (the fixed count unless adaptive)."""
        if not self._adaptive:
            return float(self.params.iterations)
        used, self.iterations_used = self.iterations_used, []
        return float(np.mean(used)) if used else 0.0

    def set_state(self, positions: np.ndarray, velocities: np.ndarray, step: int = 0,
                  time: float | None = None, solver_state: dict | None = None) -> None:
        """Replace the particle state (solver coordinates), e.g. to resume a run.

        ``time`` is the simulated time of that state; without it, ``step`` steps of the present
        dt (exact only for a fixed dt: under dt = "auto" pass the time, as a resume does).
        ``solver_state``: what the solver carried past that step (the backend's
        ``carried_state()``; a warm start's summed lambda), zeros if not given. A scene with
        emitters or sinks takes any count up to its capacity.
        """
        if len(positions) != self.backend.n and self.inflow is None:
            raise ValueError(f"{len(positions)} particles given, the scene has "
                             f"{self.backend.n}")
        self._load(np.asarray(positions), np.asarray(velocities))
        if solver_state:
            self.backend.set_carried_state(solver_state)
        self.step_count = int(step)
        self.time = float(time) if time is not None else step * self.params.dt
        if self._moving:
            self.backend.place_boundaries(self.time)
        self._fit_time_step()

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions, velocities) on the host, solver coordinates (origin = domain.min)."""
        return self.backend.get_state()

    def metrics(self, density: np.ndarray | None = None,
                state: tuple[np.ndarray, np.ndarray] | None = None) -> FrameMetrics:
        """Density error, energies, particles outside the domain, of the current state."""
        x, v = state if state is not None else self.state()
        rho = density if density is not None else self.backend.frame_density()
        return frame_metrics(self.params, self.step_count, x, v, rho, time=self.time,
                             iterations=self.mean_iterations(),
                             solver_fallbacks=self.backend.solver_fallbacks())

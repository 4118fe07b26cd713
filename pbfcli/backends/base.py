"""The stage interface every backend implements.

A backend owns the particle state and its scratch arrays, in its own memory (host for NumPy,
GPU for CuPy), and exposes the stages of Algorithm 1 (Macklin & Müller 2013) as methods that
take no arrays: :class:`pbfcli.simulation.Simulation` calls them in order, so the step reads like
the paper and is the same for every backend. Host transfers happen only in ``set_state``,
``get_state``, ``read``, ``frame_density``, ``export_frame`` and ``max_speed``.

Semantics every backend must match (the parity tests hold them to each other):

* positions are in solver coordinates (``SimParams.origin`` subtracted), dtype ``params.dtype``;
* ``find_neighbors`` fixes the pair set of the step: pairs with ``|p_i - p_j| <= h`` at the
  predicted positions. The iterations evaluate the kernels at the current positions but only on
  those pairs (a pair that moves beyond h contributes 0 because W and grad W vanish there);
* ``compute_lambda`` uses the unilateral constraint ``C_i = max(rho_i / rho0 - 1, 0)``;
* ``apply_delta`` is a Jacobi update: every Δp from the same positions, then ``p += Δp`` and
  collision response (obstacles in scene order, then the domain box, which has the last word);
* arrays returned to the host are in the original particle order.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..metrics import FRAME_SUMS, density_error, frame_sums
from ..params import SimParams
from .device import DONE

#: Names ``Backend.read`` accepts, and what they hold (shape [N, 3] or [N]).
READABLE = {
    "position": "x, positions at the start of the step [N, 3]",
    "velocity": "v [N, 3]",
    "predicted": "p, predicted / corrected positions [N, 3]",
    "lambda": "lambda of the last compute_lambda [N]",
    "density": "rho of the last compute_lambda [N]",
    "delta": "Δp of the last apply_delta, before collision response [N, 3]",
}


@dataclass
class FrameBuffers:
    """Host arrays one output frame is exported into (:meth:`Backend.export_frame`), in original
    particle order and ``params.dtype``; a GPU backend's are page-locked, so the copies into them
    overlap the next steps."""

    state: np.ndarray  # [N, 3] x in solver coordinates: the exact state a resume continues
    world: np.ndarray  # [N, 3] x + domain.min (added in float64, rounded once)
    velocity: np.ndarray  # [N, 3] v
    density: np.ndarray  # [N] rho (E1) at x
    sums: np.ndarray  # [rows, len(metrics.FRAME_SUMS)] partial sums of the frame's metrics


class Backend(ABC):
    """Particle state plus the stages of one PBF step, on one kind of device."""

    #: "numpy", "cpu" or "gpu": what ``--backend`` calls it (resolve_backend_name's answer)
    name: str = ""

    def __init__(self, params: SimParams, n_particles: int):
        self.params = params
        self.n = int(n_particles)

    # ------------------------------------------------------------------ description
    @property
    @abstractmethod
    def device(self) -> str:
        """Human-readable name of the device (CPU model or GPU card)."""

    # ------------------------------------------------------------------ state transfer
    @abstractmethod
    def set_state(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        """Load x and v ([N, 3], solver coordinates) from the host."""

    def resize(self, n_particles: int) -> None:
        """Hold ``n_particles`` from now on (emitters and sinks change the count between
        steps); the state is undefined until the next :meth:`set_state`."""
        raise NotImplementedError(f"{type(self).__name__} has a fixed particle count")

    def inflow_particles(self):
        """The state as :meth:`pbfcli.inflow.Inflow.exchange` changes it in place on the
        device (:class:`pbfcli.inflow.Particles`), or None: the state goes through the host
        (:meth:`get_state`, :meth:`set_state`)."""
        return None

    @abstractmethod
    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """x and v on the host ([N, 3] each, ``params.dtype``, original particle order)."""

    @abstractmethod
    def read(self, name: str) -> np.ndarray:
        """A named array (see :data:`READABLE`) on the host, in original particle order."""

    @abstractmethod
    def frame_density(self) -> np.ndarray:
        """rho (E1) at the current positions x, with a neighbour search of its own [N]."""

    # ------------------------------------------------------------------ moving boundaries
    #: the pose (pbfcli.motion.Pose) of every obstacle now, None for a static one
    poses: list = []

    def place_boundaries(self, t: float) -> None:
        """Put every moving obstacle at its pose at time t now (construction, resume)."""
        self._motion_times: list[float] = []
        self.place_boundaries_at(t)

    def schedule_motion(self, t0: float, dt: float, steps: int) -> None:
        """The times of the next ``steps`` steps' ends, t0 + k dt (k = 1..steps, in double):
        each :meth:`move_boundaries` takes the next. A pure function of time, so a resumed run
        moves its obstacles exactly as the uninterrupted one."""
        self._motion_times = [t0 + k * dt for k in range(steps, 0, -1)]

    def move_boundaries(self) -> None:
        """The moving obstacles' poses and velocities at the end of this step (first stage of
        a step when the scene has motion)."""
        if self._motion_times:
            self.place_boundaries_at(self._motion_times.pop())

    def place_boundaries_at(self, t: float) -> None:
        """Set the poses at time t, keeping the schedule (a backend with its own copy of the
        obstacle records overrides this to update them)."""
        self.poses = [None if obs.motion is None else obs.pose(t)
                      for obs in self.params.obstacles]

    # ------------------------------------------------------------------ stages (Algorithm 1)
    @abstractmethod
    def predict(self) -> None:
        """v += dt g; p = x + dt v (lines 1-4)."""

    @abstractmethod
    def find_neighbors(self) -> None:
        """Fix the step's neighbour pairs at the predicted positions (lines 5-7)."""

    @abstractmethod
    def compute_lambda(self) -> None:
        """rho (E1), C (E2) and lambda (E4) for every particle (lines 9-11)."""

    @abstractmethod
    def apply_delta(self) -> None:
        """Δp (E6, with s_corr E5 if enabled), p += Δp, collision response (lines 12-17).

        With ``params.solver`` set, Δp is scaled (omega, or omega / n_i) and, after
        :meth:`solver_check`, combined with the positions of the iteration before
        (:mod:`pbfcli.solver`)."""

    def solver_check(self, iteration: int) -> None:
        """The Chebyshev weight of this iteration (0-based) from the residual of the last
        compute_lambda, with the divergence safeguard (:class:`pbfcli.solver.ChebyshevSchedule`);
        called between compute_lambda and apply_delta only when the scene enables Chebyshev."""
        raise NotImplementedError(f"{type(self).__name__} has no Chebyshev iteration")

    def warm_start(self) -> None:
        """One correction (E6, collision response) by the previous step's multipliers, the sum of
        the lambda its apply_delta used (zero before the first step); called after
        find_neighbors only when the scene enables it (:mod:`pbfcli.solver`)."""
        raise NotImplementedError(f"{type(self).__name__} has no warm start")

    def carried_state(self) -> dict[str, np.ndarray]:
        """What the solver carries from one step to the next besides x and v, on the host in
        original particle order (``lambda_sum`` under warm start), for a resume."""
        return {}

    def set_carried_state(self, arrays: dict[str, np.ndarray]) -> None:
        """Load what :meth:`carried_state` returned (a resume)."""
        if arrays:
            raise ValueError(f"{type(self).__name__} carries no solver state "
                             f"({', '.join(arrays)} given)")

    def solver_fallbacks(self) -> int:
        """Steps whose accelerated iterations fell back to plain ones since the last call."""
        return 0

    def enforce_boundaries(self) -> None:
        """Collision response alone on p (a solve of zero iterations still keeps the walls)."""
        raise NotImplementedError(f"{type(self).__name__} cannot run zero iterations")

    @abstractmethod
    def update_velocity(self) -> None:
        """v = (p - x) / dt, then restitution and friction where p touches a wall (line 21)."""

    @abstractmethod
    def apply_vorticity(self) -> None:
        """Vorticity confinement (E7) as a velocity change dt f (line 22)."""

    @abstractmethod
    def apply_viscosity(self) -> None:
        """XSPH viscosity (E8) (line 22)."""

    @abstractmethod
    def commit_positions(self) -> None:
        """x = p (line 23)."""

    # ------------------------------------------------------------------ frames
    def frame_buffers(self) -> FrameBuffers:
        """A new set of host buffers for :meth:`export_frame`."""
        n, real = self.n, self.params.dtype
        return FrameBuffers(state=np.empty((n, 3), real), world=np.empty((n, 3), real),
                            velocity=np.empty((n, 3), real), density=np.empty(n, real),
                            sums=np.empty((1, len(FRAME_SUMS)), np.float64))

    def export_frame(self, into: FrameBuffers):
        """Fill ``into`` with the current state, its frame density and its metric sums.

        Returns a mark whose ``synchronize()`` waits until ``into`` is filled: a GPU backend
        queues the work and the copies and returns at once. This default fills it now.
        """
        x, v = self.get_state()
        density = self.frame_density()
        into.state[...] = x
        into.world[...] = (np.asarray(x, dtype=np.float64)
                           + np.asarray(self.params.origin, dtype=np.float64))
        into.velocity[...] = v
        into.density[...] = density
        into.sums[...] = frame_sums(x, v, density, self.params)
        return DONE

    def max_speed(self) -> float:
        """The fastest particle's speed now (m/s), for the CFL-limited step (dt = "auto")."""
        _, v = self.get_state()
        return float(np.sqrt((np.asarray(v, dtype=np.float64) ** 2).sum(axis=1).max())) \
            if len(v) else 0.0

    def density_error(self) -> float:
        """Average density error (rho/rho0 - 1 over rho > rho0) of the last compute_lambda.

        Used by the adaptive solve between iterations. This default reads the densities back;
        a GPU backend may reduce on the device.
        """
        return density_error(self.read("density"), self.params.rest_density)[0]

    def set_time_step(self, dt: float) -> None:
        """Change the solver step (dt = "auto"); a backend caching dt must override this."""
        self.params = dataclasses.replace(self.params, dt=float(dt))

    # ------------------------------------------------------------------ execution
    def run_steps(self, count: int, step: Callable[[], None]) -> None:
        """Run ``step`` (which calls the stages above) ``count`` times.

        A GPU backend may override this to capture the stage launches of ``step`` in a graph.
        """
        for _ in range(count):
            step()

    def synchronize(self) -> None:
        """Wait for queued device work (no-op on the CPU)."""

"""Faster-converging constraint iterations: the options and the per-step coefficient schedule.

The plain solve is Jacobi: every iteration computes lambda at the current positions (E1-E4) and
moves every particle by its Δp (E6) at once. Three ways to converge faster keep that structure:

* Over-relaxation (Macklin et al. 2014, "Unified particle physics for real-time applications",
  Eq. 11): the correction is scaled, Δp_i <- omega Δp_i, or averaged over the constraints that
  move particle i, Δp_i <- (omega / n_i) Δp_i, with n_i the particle's neighbour count plus its
  own constraint.
* Chebyshev semi-iteration (Wang 2015, "A Chebyshev semi-iterative approach for accelerating
  projective and position-based dynamics", Eq. 12): with p^k the positions after k iterations
  and p̂^{k+1} = p^k + gamma Δp^k the (under-relaxed) Jacobi result,

      p^{k+1} = p^{k-1} + w_{k+1} (p̂^{k+1} - p^{k-1})

  where w = 1 for the first ``delay`` iterations, w = 2 / (2 - rho^2) at the first accelerated
  one and w_{k+1} = 4 / (4 - rho^2 w_k) after it; rho is the spectral radius of the Jacobi
  iteration. Here gamma is ``omega`` (one scale of the Jacobi correction for both options).

* Warm start: every step begins with one correction (E6) by the previous step's multipliers, the
  sum of the lambda its iterations applied (PBF computes lambda afresh in every iteration, E4,
  so there is nothing else to carry over). The warm pass does not add to the sum it hands on: a
  sum that included it would grow from step to step and inject energy (measured,
  scripts/warm_start_probe.py); with a single iteration per step the sum alternates and
  overshoots, so the scene check refuses that.

rho = "auto" is estimated in every step from the plain iterations before the first accelerated
one: the largest ratio r_k / r_{k-1} of the residual r = sum_i max(rho_i / rho0 - 1, 0) (the
unilateral constraint's L1 norm, what the average density error measures), capped at
:data:`RHO_AUTO_MAX`. A ratio of 1 or more (Jacobi itself not contracting) gives rho = 0, that is
no acceleration in that step.

Safeguard: where an accelerated iteration leaves the residual larger than the one before it
(the iteration diverging, as it may with nonlinear, unilateral constraints or an overestimated
rho), the rest of that step runs plain (w = 1); the step counts as one solver fallback, a
per-frame metric.

:class:`ChebyshevSchedule` is the one definition of that logic on the host; the GPU backend
runs the same recurrence on the device (``pbf_solver_check`` in kernels/lambda.cu) so that a
captured graph of steps keeps it, and the parity tests hold the two to each other.
"""

from __future__ import annotations

from dataclasses import dataclass

#: rho = "auto" never exceeds this: w stays at most 2 / (2 - rho^2) ~ 1.82 at the first
#: accelerated iteration, and the recurrence's limit 2 / (1 + sqrt(1 - rho^2)) at most ~ 1.52.
RHO_AUTO_MAX = 0.95


@dataclass(frozen=True)
class SolverSettings:
    """The iteration options of a scene's ``[simulation.solver]`` (absent: plain Jacobi)."""

    omega: float = 1.0  # scale of each Jacobi correction (Macklin's omega; Wang's gamma)
    average: bool = False  # divide the correction by the constraint count n_i
    warm_start: bool = False  # a first correction with the previous step's summed lambda
    chebyshev: bool = False  # Chebyshev semi-iterative acceleration
    rho: float | None = None  # spectral radius estimate; None = "auto" (per step, measured)
    delay: int = 1  # plain iterations before the first accelerated one (>= 1)

    @classmethod
    def from_scene(cls, scene) -> "SolverSettings | None":
        """The settings of a validated scene, or None when the section is absent (plain)."""
        if not scene.enabled("simulation.solver"):
            return None
        g = scene.get
        rho = g("simulation.solver.rho")
        return cls(omega=float(g("simulation.solver.omega")),
                   average=bool(g("simulation.solver.average")),
                   warm_start=bool(g("simulation.solver.warm_start")),
                   chebyshev=bool(g("simulation.solver.chebyshev")),
                   rho=None if rho == "auto" else float(rho),
                   delay=int(g("simulation.solver.delay")))

    @property
    def scaled(self) -> bool:
        """Whether the Jacobi correction is scaled at all (omega != 1 or averaging)."""
        return self.average or self.omega != 1.0

    def describe(self) -> str:
        """The options in words (``pbf run --explain``)."""
        parts = []
        if self.scaled:
            parts.append(f"omega {self.omega:g}" + (" / n_i" if self.average else ""))
        if self.warm_start:
            parts.append("warm start")
        if self.chebyshev:
            rho = "auto" if self.rho is None else f"{self.rho:g}"
            parts.append(f"Chebyshev (rho {rho}, after {self.delay} plain)")
        return ", ".join(parts) or "plain Jacobi"


def chebyshev_weight(rho: float, previous: float, first: bool) -> float:
    """Wang 2015, Eq. 12: w = 2 / (2 - rho^2) at the first accelerated iteration, then
    4 / (4 - rho^2 w_prev)."""
    r2 = rho * rho
    return 2.0 / (2.0 - r2) if first else 4.0 / (4.0 - r2 * previous)


class ChebyshevSchedule:
    """The per-step state of the Chebyshev iteration: call :meth:`weight` once per iteration
    with the residual of the positions that iteration starts from; it returns the weight w of
    that iteration's combination (1 = plain). ``fallbacks`` counts the steps that fell back."""

    def __init__(self, settings: SolverSettings):
        self.settings = settings
        self.fallbacks = 0
        self._previous_residual = 0.0
        self._previous_weight = 1.0
        self._rho = 0.0
        self._plain = False

    def weight(self, k: int, residual: float) -> float:
        """w for iteration ``k`` (0-based), given r_k = sum_i max(C_i, 0) at its start."""
        s = self.settings
        if k == 0:
            self._plain, self._rho, self._previous_weight = False, 0.0, 1.0
        else:
            ratio = residual / self._previous_residual if self._previous_residual > 0 else 0.0
            if k <= s.delay and s.rho is None:  # r_k of plain iterations only
                self._rho = max(self._rho, ratio)
            if self._previous_weight != 1.0 and residual > self._previous_residual \
                    and not self._plain:
                self._plain = True  # the accelerated iterate grew the error: plain from here
                self.fallbacks += 1
        self._previous_residual = residual
        w = 1.0
        if k >= s.delay and not self._plain:
            rho = s.rho if s.rho is not None else (self._rho if self._rho < 1.0 else 0.0)
            rho = min(rho, RHO_AUTO_MAX) if s.rho is None else rho
            if rho > 0:
                w = chebyshev_weight(rho, self._previous_weight, k == s.delay)
        self._previous_weight = w
        return w

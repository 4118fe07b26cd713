"""The piston wave maker against linear wave-maker theory (Biesel & Suquet 1951).

A piston of stroke S (displacement (S/2) sin(omega t)) in water of depth d makes progressive
waves of height H far from it (beyond the evanescent modes, a few d), with

    H / S = 2 (cosh 2kd - 1) / (sinh 2kd + 2kd)          (Biesel's transfer function)
    omega^2 = g k tanh(kd)                              (linear dispersion)

:func:`simulate_piston` runs a flume of that depth with ``[domain.piston]`` and measures H at
eight gauges over one wavelength from 2 d from the piston (there the evanescent modes have
decayed to under 1 % for 0.5 <= k d <= 2). The water height over a gauge is the particles' volume (s^3 each, the
lattice's) weighted by a triangle of half-width b = 4 s around the gauge, over the flume's width
times b: by continuity that is the free surface averaged with the same weight, whose amplitude is
the wave's times sinc^2(k b / 2) (divided out). A column of particles moving in and out then
changes the height smoothly, where a count in a slab or the highest particle would jump by whole
columns. A gauge's H is twice the amplitude of the least-squares fit a cos(omega t) + b sin(omega
t) + c of that height over a window after the wave front has passed and before the reflection
from the far wall returns (both travel at the group velocity).

A particle fluid damps a wave as it travels (numerical viscosity, which shrinks with the
spacing), while Biesel's H is that of an inviscid fluid. So the gauges' heights are fitted with
H(x) = H0 exp(-alpha x) in the distance x from the piston's mean face: H0, the height the piston
made, is what the theory predicts; alpha is the fluid's damping, reported as the height lost
per wavelength travelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

G = 9.81


def wavenumber(omega: float, depth: float, g: float = G) -> float:
    """k of omega^2 = g k tanh(kd), by Newton's method from the deep-water guess."""
    k = max(omega * omega / g, omega / math.sqrt(g * depth))
    for _ in range(100):
        f = g * k * math.tanh(k * depth) - omega * omega
        df = g * math.tanh(k * depth) + g * k * depth / math.cosh(k * depth) ** 2
        step = f / df
        k -= step
        if abs(step) < 1e-14 * k:
            break
    return k


def period_for(kd: float, depth: float, g: float = G) -> float:
    """The wave period T whose wavenumber gives k d = ``kd`` in water ``depth`` deep."""
    k = kd / depth
    return 2.0 * math.pi / math.sqrt(g * k * math.tanh(kd))


def wavelength_for(kd: float, depth: float) -> float:
    """L = 2 pi / k of k d = ``kd`` in water ``depth`` deep."""
    return 2 * math.pi * depth / kd


def biesel_ratio(kd: float) -> float:
    """H / S of a piston wave maker (Biesel's transfer function)."""
    return 2.0 * (math.cosh(2 * kd) - 1.0) / (math.sinh(2 * kd) + 2 * kd)


def group_velocity(kd: float, depth: float, g: float = G) -> float:
    """c_g = (c / 2) (1 + 2kd / sinh 2kd)."""
    k = kd / depth
    c = math.sqrt(g * math.tanh(kd) / k)
    return 0.5 * c * (1.0 + 2 * kd / math.sinh(2 * kd))


@dataclass
class WaveResult:
    kd: float
    period: float
    stroke: float
    theory: float  # H of Biesel's transfer function (m)
    measured: float  # H fitted at the gauges (m), their mean
    spread: float  # the gauges' rms misfit about the decay fit (m)
    window: tuple[float, float]  # the farthest gauge's measuring window (s)
    particles: int
    gauges: tuple[float, ...]  # distances of the gauges from the piston's mean face (m)
    gauge_heights: tuple[float, ...]  # H fitted at each gauge (m)
    generated: float  # H0 of the fit H(x) = H0 exp(-alpha x): the height the piston made (m)
    generated_error: float  # H0's standard error, relative
    damping: float  # alpha of that fit (1/m)
    depth: float  # the water's (m)

    @property
    def error(self) -> float:
        """The generated height's relative error against Biesel's."""
        return self.generated / self.theory - 1.0

    @property
    def loss_per_wavelength(self) -> float:
        """The fraction of its height a wave loses over one wavelength of travel."""
        return 1.0 - math.exp(-self.damping * wavelength_for(self.kd, self.depth))


GAUGES = 8  # over one wavelength from 2 d
FIRST_GAUGE_DEPTHS = 2.0  # the first evanescent mode decays as exp(-k1 x), k1 d > 2.4 here
WINDOW_PERIODS = 3.0  # the farthest gauge's measuring window, at least
STARTUP_PERIODS = 2.0  # a gauge's window opens this long after the wave front has passed it
REFLECTION_PERIODS = 0.5  # and closes this long before the far wall's reflection is back


def measuring_window(position, length: float, period: float, cg: float):
    """(start, end) of the window of a gauge at ``position`` in a flume ``length`` long: after
    the front and the start-up transient, before the reflection (both at the group velocity)."""
    return (position / cg + STARTUP_PERIODS * period,
            (2 * length - position) / cg - REFLECTION_PERIODS * period)


def flume_length(kd: float, depth: float, g: float = G) -> float:
    """A flume long enough that the farthest gauge's :func:`measuring_window` holds
    ``WINDOW_PERIODS`` periods; at least 4 m."""
    period, cg = period_for(kd, depth, g), group_velocity(kd, depth, g)
    farthest = FIRST_GAUGE_DEPTHS * depth + wavelength_for(kd, depth) + 0.1  # + piston offset
    periods = WINDOW_PERIODS + STARTUP_PERIODS + REFLECTION_PERIODS
    return max(4.0, farthest + 0.5 * periods * period * cg)


def flume_scene(kd: float, depth: float, spacing: float, length: float, width_layers: int,
                wave_steepness: float, backend: str, iterations: int = 4, cfl: float = 0.25):
    """The flume of one case as a validated Scene: water ``depth`` deep, a piston at -x whose
    stroke gives H = steepness x wavelength by Biesel's ratio, ``width_layers`` particles
    across (a slice with frictionless side walls: the waves are two-dimensional)."""
    from .scene import scene_from_document

    period = period_for(kd, depth)
    wavelength = wavelength_for(kd, depth)
    stroke = wave_steepness * wavelength / biesel_ratio(kd)
    width = width_layers * spacing
    cg = group_velocity(kd, depth)
    # until the reflection from the far wall is back at the nearest gauge
    duration = (2 * length - FIRST_GAUGE_DEPTHS * depth) / cg
    dt = min(0.004, cfl * spacing / math.sqrt(G * depth))  # CFL on the shallow-water speed
    doc = {
        "simulation": {"duration": duration, "dt": dt, "iterations": iterations,
                       "precision": "float32", "backend": backend},
        "fluid": {"spacing": spacing,
                  "block": [{"min": [0.0, 0.0, 0.0], "max": [length, depth, width]}]},
        # no XSPH: its smoothing damps the waves, and a flume needs no numerical viscosity
        "physics": {"gravity": [0.0, -G, 0.0]},
        "domain": {"max": [length, 2.5 * depth, width],
                   "piston": {"face": "-x", "motion": {
                       "type": "oscillate", "axis": [1.0, 0.0, 0.0], "amplitude": stroke / 2,
                       "period": period}}},
        "output": {"fps": max(25.0, 16.0 / period)},
    }
    return scene_from_document(doc, source=f"<flume kd={kd:g}>"), period, stroke


def simulate_piston(kd: float, depth: float = 0.15, spacing: float = 0.0125,
                    length: float | None = None, width_layers: int = 3, steepness: float = 0.01,
                    backend: str = "cpu", iterations: int = 4, cfl: float = 0.25,
                    progress=None) -> WaveResult:
    """Run the flume of one k d and measure the wave height (see the module docstring);
    ``length`` None: :func:`flume_length`."""
    from .simulation import Simulation

    if length is None:
        length = flume_length(kd, depth)
    scene, period, stroke = flume_scene(kd, depth, spacing, length, width_layers, steepness,
                                        backend, iterations, cfl)
    sim = Simulation(scene)
    params = sim.params
    wavelength = wavelength_for(kd, depth)
    cg = group_velocity(kd, depth)
    piston_mean = stroke / 2 + params.h  # the piston's mean position (scene.piston_position)
    first = FIRST_GAUGE_DEPTHS * depth
    gauges = piston_mean + np.linspace(first, first + wavelength, GAUGES)
    starts, ends = measuring_window(gauges, length, period, cg)
    width = width_layers * spacing
    reach = 4 * spacing  # the triangle window's half-width b
    transfer = _sinc(kd / depth * reach / 2) ** 2
    times, heights = [], []
    origin_x = params.origin[0]
    for frame in range(params.n_frames + 1):
        if frame:
            sim.advance_frame()
        if progress:
            progress(frame, params.n_frames)
        if sim.time < starts[0] - period:
            continue
        x, _ = sim.state()
        xs = np.asarray(x[:, 0], dtype=np.float64) + origin_x
        weights = [np.maximum(0.0, 1.0 - np.abs(xs - g) / reach).sum() for g in gauges]
        heights.append([w * spacing**3 / (reach * width) for w in weights])
        times.append(sim.time)
    t, eta = np.asarray(times), np.asarray(heights)
    omega = 2 * math.pi / period
    fitted = []
    for k in range(len(gauges)):
        inside = (t >= starts[k]) & (t <= ends[k])
        if ends[k] - starts[k] < period or inside.sum() < 8:
            raise ValueError(f"k d = {kd}: the measuring window {starts[k]:.2f}..{ends[k]:.2f} s"
                             f" at the gauge {k} holds {int(inside.sum())} frames; lengthen "
                             "the flume")
        basis = np.stack([np.cos(omega * t[inside]), np.sin(omega * t[inside]),
                          np.ones(inside.sum())], axis=1)
        (a, b, _), *_ = np.linalg.lstsq(basis, eta[inside, k], rcond=None)
        fitted.append(2.0 * math.hypot(a, b) / transfer)
    distance = gauges - piston_mean
    generated, damping, spread, generated_error = decay_fit(distance, np.asarray(fitted))
    return WaveResult(kd, period, stroke, biesel_ratio(kd) * stroke, float(np.mean(fitted)),
                      spread, (float(starts[-1]), float(ends[-1])), sim.n_particles,
                      tuple(float(x) for x in distance), tuple(float(h) for h in fitted),
                      generated, generated_error, damping, depth)


def decay_fit(distance: np.ndarray, heights: np.ndarray) -> tuple[float, float, float, float]:
    """(H0, alpha, rms misfit, relative standard error of H0) of the least-squares fit
    log H = log H0 - alpha x (the intercept's standard error of a straight-line regression)."""
    basis = np.stack([np.ones_like(distance), -distance], axis=1)
    log_heights = np.log(heights)
    (log_h0, alpha), *_ = np.linalg.lstsq(basis, log_heights, rcond=None)
    h0 = math.exp(log_h0)
    misfit = heights - h0 * np.exp(-alpha * distance)
    residual = log_heights - (log_h0 - alpha * distance)
    n = len(distance)
    spread_x = float(np.sum((distance - distance.mean()) ** 2))
    log_error = math.sqrt(float(residual @ residual) / max(n - 2, 1)
                          * (1.0 / n + distance.mean() ** 2 / spread_x))
    return h0, float(alpha), float(np.sqrt(np.mean(misfit**2))), log_error


def _sinc(x: float) -> float:
    return 1.0 if x == 0 else math.sin(x) / x


def table(results: list[WaveResult], header: str = "") -> str:
    """The Markdown table of a set of cases."""
    lines = [header] if header else []
    lines += ["| k d | T (s) | stroke S (mm) | H theory (mm) | H0 generated (mm) | error (± 1 s.e.) | "
              "height lost per wavelength | gauges' mean H (mm) | misfit (mm) | window (s) | "
              "particles |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        lines.append(f"| {r.kd:.2f} | {r.period:.3f} | {1e3 * r.stroke:.2f} | "
                     f"{1e3 * r.theory:.2f} | {1e3 * r.generated:.2f} | {100 * r.error:+.1f} ± "
                     f"{100 * r.generated_error * r.generated / r.theory:.1f} % | "
                     f"{100 * r.loss_per_wavelength:.0f} % | {1e3 * r.measured:.2f} | "
                     f"{1e3 * r.spread:.2f} | {r.window[0]:.1f}-{r.window[1]:.1f} | "
                     f"{r.particles:,} |")
    return "\n".join(lines)

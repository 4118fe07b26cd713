"""The dam break against laboratory data: the surge front of Martin & Moyce (1952).

Martin, J. C. and Moyce, W. J. (1952), "An experimental study of the collapse of liquid columns
on a rigid horizontal plane", Phil. Trans. R. Soc. Lond. A 244, 312-324. A column of width a and
height n^2 a (n^2 = 2 here) collapses; the front x is reported normalised as Z = x / a against
T = t sqrt(2 g / a). The points below are the a = 2.25 in, n^2 = 2 series of their Figure 3 as
digitised for PySPH's dam-break example (pysph/examples/db_exp_data.py); they are used as
published, with no fitting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .metrics import surge_front

#: (T, Z) of Martin & Moyce (1952), Figure 3, a = 2.25 in, n^2 = 2.
MARTIN_MOYCE_T = np.array([0.832, 1.219, 1.997, 2.547, 3.345, 4.034, 4.418, 5.091, 5.685,
                           6.306, 6.822, 7.439, 8.031, 8.633, 9.237])
MARTIN_MOYCE_Z = np.array([1.217, 1.474, 2.292, 2.995, 4.134, 4.944, 5.881, 6.980, 7.945,
                           8.966, 9.986, 10.963, 11.977, 13.005, 13.970])


@dataclass(frozen=True)
class FrontComparison:
    """Simulated and measured front at the laboratory's T (only where the run reaches it)."""

    T: np.ndarray
    Z_lab: np.ndarray
    Z_sim: np.ndarray

    @property
    def relative_error(self) -> np.ndarray:
        return (self.Z_sim - self.Z_lab) / self.Z_lab

    def table(self) -> str:
        rows = ["| T | Z lab | Z sim | error |", "| --- | --- | --- | --- |"]
        for t, zl, zs, e in zip(self.T, self.Z_lab, self.Z_sim, self.relative_error):
            rows.append(f"| {t:.2f} | {zl:.2f} | {zs:.2f} | {100 * e:+.1f} % |")
        return "\n".join(rows)


def dam_break_front(times: np.ndarray, positions: list[np.ndarray], column_width: float,
                    spacing: float, gravity: float = 9.81) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (T, Z) of a dam-break run from its frames (solver coordinates, wall at x = 0)."""
    T = np.asarray(times) * np.sqrt(2.0 * gravity / column_width)
    Z = np.array([surge_front(x, spacing) for x in positions]) / column_width
    return T, Z


def compare_martin_moyce(T: np.ndarray, Z: np.ndarray, z_max: float | None = None) -> \
        FrontComparison:
    """Interpolate the simulated front at the laboratory's T, within the simulated time span
    and (if given) before the front reaches z_max (the far wall, where the lab tank went on)."""
    keep = (MARTIN_MOYCE_T >= T[0]) & (MARTIN_MOYCE_T <= T[-1])
    if z_max is not None:
        reach = T[np.argmax(Z >= z_max)] if np.any(Z >= z_max) else np.inf
        keep &= MARTIN_MOYCE_T < reach
    t_lab = MARTIN_MOYCE_T[keep]
    return FrontComparison(T=t_lab, Z_lab=MARTIN_MOYCE_Z[keep], Z_sim=np.interp(t_lab, T, Z))


def simulate_dam_break_front(scene_path: str, overrides=()) -> FrontComparison:
    """Run a dam-break scene (first fluid block = the column, at the x = domain.min wall) and
    compare its front with Martin & Moyce."""
    from .scene import load_scene
    from .simulation import Simulation

    scene = load_scene(scene_path, overrides)
    sim = Simulation(scene)
    block = scene.get("fluid.block")[0]
    a = block["max"][0] - block["min"][0]
    times, frames = [sim.time], [sim.state()[0]]
    for _ in range(sim.params.n_frames):
        sim.advance_frame()
        times.append(sim.time)
        frames.append(sim.state()[0])
    T, Z = dam_break_front(np.array(times), frames, a, sim.params.spacing,
                           float(np.linalg.norm(sim.params.gravity)))
    return compare_martin_moyce(T, Z, z_max=(sim.params.domain_size[0] - sim.params.h) / a)

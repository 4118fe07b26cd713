"""``--resume``: whether a trajectory may be continued, and the state it continues from."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scene import Scene
from ..simulation import Setup, Simulation
from ..trajectory import IsolationFailed, ResumePoint, Trajectory, isolated, writer_alive
from ..trajectory import repair


def recover(scene: Scene, path: Path) -> tuple[ResumePoint, bool]:
    """Where the trajectory at ``path`` continues, and whether it is marked complete, checked
    in a helper process first (read only), so that a file whose damage crashes the HDF5
    library or makes it loop is reported, not the crash or the hang of this process, and a
    refused file is left as it was."""
    try:
        return isolated(check_resumable, scene, path)
    except IsolationFailed as exc:
        raise InputError(f"--resume: {str(path)!r} is damaged past repair ({exc}); pass "
                         "--overwrite (without --resume) to start afresh") from None


def check_resumable(scene: Scene, path: Path) -> tuple[ResumePoint, bool]:
    """Refuse a trajectory written from another scene, still being written, or damaged where
    a resume would build on it; else where it continues (:meth:`Trajectory.resume_point`) and
    whether it is marked complete."""
    try:
        traj = Trajectory(path)
    except InputError as exc:
        raise InputError(f"--resume: {exc}; pass --overwrite (without --resume) to start "
                         "afresh") from None
    with traj:
        attrs = traj.attrs
        # only a writer known alive is refused: one on another host cannot be told from a job
        # killed there and resubmitted here, the usual way a batch run is resumed
        if traj.status == "running" and writer_alive(attrs, elsewhere=False):
            raise InputError(f"--resume: {str(path)!r} is being written by a run that is still "
                             f"going (pid {attrs.get('writer_pid', '?')} on "
                             f"{attrs.get('writer_host', '?')}); let it finish or stop it first")
        ours = json.loads(scene.resolved_json())
        theirs = traj.scene
        if ours != theirs:
            keys = _differences(ours, theirs)
            shown = ", ".join(keys[:3]) + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")
            raise InputError(f"--resume: {str(path)!r} was written from a different scene "
                             f"(differs in {shown}); give the same scene and --set overrides, or "
                             "another -o")
        try:
            point = traj.resume_point(progress=repair.progress)
        except InputError as exc:
            raise InputError(f"--resume: {exc}; pass --overwrite (without --resume) to start "
                             "afresh") from None
        expected = traj.frames_expected
        finished = traj.status == "complete" and expected is not None and \
            point.frames >= expected
        problem = repair.resume_write_problem(path, point.frames) \
            if point.frames and not finished else None
        if problem:  # refused before anything is written: the file stays as it was
            raise InputError(f"--resume: {str(path)!r}: damaged pbf trajectory (its frames "
                             f"read, but continuing it fails: {problem}); pass --overwrite "
                             "(without --resume) to start afresh")
        return point, finished


@dataclass(frozen=True)
class ResumeState:
    """The last complete frame of a checked trajectory: what a resumed run continues from."""

    frames: int  # complete frames the file keeps; the state is that of frame ``frames - 1``
    step: int
    positions: np.ndarray  # [N, 3], solver coordinates
    velocities: np.ndarray  # [N, 3]
    time: float  # simulated, as the solver accumulated it
    solver_state: dict  # what the solver carried past the step (a warm start's summed lambda)
    inflow: np.ndarray | None  # the emitters' state (pbfcli.inflow); None for a fixed count

    def restore(self, sim: Simulation) -> None:
        """Put this state into ``sim``: particles, step, time, solver and emitters."""
        sim.set_state(self.positions, self.velocities, self.step, time=self.time,
                      solver_state=self.solver_state)
        if sim.inflow is not None:
            sim.inflow.set_state(self.inflow)


def resume_state(path: Path, point: ResumePoint) -> ResumeState | None:
    """The state of the last complete frame that ``point`` keeps of the trajectory at ``path``
    (checked by :func:`recover`); None where it keeps none (the run starts afresh)."""
    if point.frames == 0:
        return None
    with Trajectory(path) as traj:
        k = point.frames - 1
        step, positions, velocities = traj.resume_state(k)
        return ResumeState(frames=point.frames, step=step, positions=positions,
                           velocities=velocities, time=float(traj.times[k]),
                           solver_state=traj.solver_state(k), inflow=traj.resume_inflow(k))


def dropped_note(path: Path, point: ResumePoint) -> str | None:
    """The line that says a resume writes the file's last counted frame again, and why; None
    where it keeps every frame."""
    if not point.dropped:
        return None
    then = (f"continuing from frame {point.frames - 1} and writing frame {point.frames} "
            "again") if point.frames else "starting afresh"
    return f"--resume: {str(path)!r}: {point.dropped}; {then}"


def check_same_run(path: Path, setup: Setup) -> None:
    """Refuse to continue a trajectory on another backend or with another particle count or
    capacity than this run's."""
    with Trajectory(path) as traj:
        attrs = traj.attrs
        if attrs.get("backend") != setup.backend_name:
            raise InputError(f"--resume: {str(path)!r} was written on the {attrs.get('backend')} "
                             f"backend, this run would use {setup.backend_name}; "
                             f"{_backend_advice(attrs.get('backend'), setup)}")
        if traj.capacity != (setup.capacity if setup.inflow is not None else None):
            raise InputError(f"--resume: {str(path)!r} was written with a capacity of "
                             f"{traj.capacity} particles, this run has {setup.capacity}")
        if traj.n_particles != setup.n_particles:
            raise InputError(f"--resume: {str(path)!r} holds {traj.n_particles} particles, the "
                             f"scene gives {setup.n_particles}")


def _backend_advice(written_on, setup: Setup) -> str:
    """How to continue a file on the backend it was written on."""
    if written_on == "cpu" and setup.backend_name == "numpy" and \
            "Numba" in setup.backend_reason:
        return ("install Numba (pip install numba) to continue it identically on the cpu "
                "backend")
    return f"pass --backend {written_on} to continue it identically"


def _differences(a, b, prefix: str = "") -> list[str]:
    """The keys (dotted, ``[i]`` for a list of tables) where two resolved scenes differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                out.append(name)
            else:
                out += _differences(a[key], b[key], name)
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and \
            all(isinstance(x, dict) for x in a + b):
        out = []
        for i, (x, y) in enumerate(zip(a, b)):
            out += _differences(x, y, f"{prefix}[{i}]")
        return out
    return [] if a == b else [prefix or "the scene"]

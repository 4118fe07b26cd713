"""What a trajectory holds, for ``pbf info``: scene, backend, frames, state, metrics summary.

Reads only (never writes, not even beside the file), and works on a file a run is still writing
(SWMR) or a run left behind when it was killed.
"""

from __future__ import annotations

import math
import shlex
from pathlib import Path

import numpy as np

from .errors import InputError, one_line
from .metrics import FRAME_METRICS
from .trajectory import IsolationFailed, Trajectory, isolated, writer_alive
from .trajectory.repair import progress, resume_write_problem


def _number(value):
    value = value.item() if isinstance(value, np.generic) else value
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def trajectory_info(path: str | Path) -> dict:
    """A JSON-ready description of the trajectory at ``path`` (see :func:`_describe`), read in
    a child process: a file whose damage crashes the HDF5 library or makes it loop is reported
    as damaged, one line, within seconds."""
    try:
        return isolated(_checked_describe, path)
    except IsolationFailed as exc:
        raise InputError(f"{str(path)!r}: damaged pbf trajectory ({exc})") from None


def damage_error(info: dict) -> InputError | None:
    """The one-line error of a description whose file is damaged, None if it is not."""
    if not info["damaged"]:
        return None
    return InputError(f"{str(info['path'])!r}: damaged pbf trajectory ({info['damaged']}; "
                      f"{info['frames_verified']} of {info['frames']} frames verify)")


def _checked_describe(path: str | Path) -> dict:
    try:
        return _describe(path, progress)
    except InputError:
        raise
    except Exception as exc:  # a damaged value that the reader let through
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{str(path)!r}: damaged pbf trajectory ({first})") from None


def _describe(path: str | Path, alive=None) -> dict:
    """A JSON-ready description of the trajectory at ``path``.

    ``state`` is one of ``complete``; ``running`` (a live writer); ``interrupted`` (the run
    stopped on an error, see ``message``, or was killed); ``resumable`` says whether
    ``pbf run --resume`` can continue it (it has a complete frame, is not complete, its last
    frames and saved state verify, and a trial of the resume's writes in memory succeeds:
    :func:`.trajectory.repair.resume_write_problem`). Every complete frame is read, which
    verifies its checksums: ``frames_verified`` counts those that verify from the first,
    ``damaged`` says what is wrong with the next one (None: nothing), and the metrics cover the
    verified ones.
    """
    with Trajectory(path) as traj:
        check = traj.verify(alive)
        attrs = traj.attrs
        status = str(attrs.get("status", "unknown"))
        expected = traj.frames_expected
        frames = traj.n_frames
        state, message = _run_state(attrs, status, frames, expected)
        scene = traj.scene
        verified = check.verified
        resumable = _resumable(traj, path, check, state, frames)
        times, summary = _metrics_summary(traj, verified)
        source = str(attrs.get("scene_source", "") or "")
        counts = _particle_counts(traj, verified)
        return {
            "path": str(path),
            "scene": _scene_name(source),
            "scene_source": source,
            "scene_overrides": _json_list(attrs.get("scene_overrides", "[]")),
            "backend": str(attrs.get("backend", "?")),
            "device": str(attrs.get("device", "?")),
            "precision": str(attrs.get("precision", "?")),
            "software_version": str(attrs.get("software_version", "?")),
            "created": str(attrs.get("created", "")),
            "n_particles": traj.n_particles,
            "particle_counts": counts,
            "frames": frames,
            "frames_verified": verified,
            "damaged": check.damage,
            "checksums": check.checksums,
            "frames_expected": expected,
            "time": _number(float(times[-1])) if len(times) else None,
            "end_time": _end_time(scene),
            "status": status,
            "state": state,
            "interrupted_at_frame": frames if state == "interrupted" else None,
            "message": message,
            "resumable": resumable,
            "resumed": int(attrs.get("resumed", 0) or 0),
            "fields": list(traj.fields),
            "metrics": summary,
        }


def _run_state(attrs, status: str, frames: int, expected: int | None) -> tuple[str, str]:
    """The run's state (complete, running, interrupted) and its message."""
    message = str(attrs.get("message", "") or "")
    if status == "complete" and (expected is None or frames >= expected):
        return "complete", message
    if status == "running" and writer_alive(attrs):
        return "running", message
    if status == "running":
        message = f"the writing process is gone (killed?) (pid {attrs.get('writer_pid', '?')})"
    return "interrupted", message


def _resumable(traj: Trajectory, path, check, state: str, frames: int) -> bool:
    """Whether ``pbf run --resume`` can continue the file, as it decides: the frames kept
    verify, and writing on works."""
    if state != "interrupted" or frames <= 0:
        return False
    try:
        kept = traj.resume_point(check=check).frames
    except InputError:
        kept = 0
    return kept > 0 and resume_write_problem(path, kept) is None


def _metrics_summary(traj: Trajectory, verified: int) -> tuple[list, dict]:
    """The times of the ``verified`` frames, and first/last/min/max of each frame metric."""
    if not verified:
        return [], {}
    metrics = traj.metrics(verified)
    summary = {}
    for name in FRAME_METRICS:
        values = np.asarray(metrics[name])
        if len(values) == 0:
            continue
        finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values
        summary[name] = {
            "first": _number(values[0]), "last": _number(values[-1]),
            "min": _number(finite.min()) if len(finite) else None,
            "max": _number(finite.max()) if len(finite) else None,
        }
    return metrics["time"], summary


def _scene_name(source: str) -> str:
    """The scene file's stem ("scene" where the scene came from no file)."""
    return Path(source).stem if source and not source.startswith("<") else "scene"


def _particle_counts(traj: Trajectory, verified: int) -> dict | None:
    """Emitters and sinks: the capacity and the count of the verified frames, first, last,
    min, max (None: a fixed count)."""
    if not traj.varying:
        return None
    counts = traj.counts[:verified] if verified else None
    if counts is None:
        return {"capacity": traj.capacity, "first": None, "last": None, "min": None,
                "max": None}
    return {"capacity": traj.capacity, "first": int(counts[0]), "last": int(counts[-1]),
            "min": int(counts.min()), "max": int(counts.max())}


def _particles_text(info: dict) -> str:
    """The particle count, or the counts of a run with emitters and sinks."""
    counts = info.get("particle_counts")
    if not counts:
        return f"{info['n_particles']:,}"
    if counts["first"] is None:
        return f"{info['n_particles']:,} at the start, capacity {counts['capacity']:,}"
    return (f"{counts['first']:,} first / {counts['last']:,} last / {counts['min']:,} min / "
            f"{counts['max']:,} max (emitters and sinks; capacity {counts['capacity']:,})")


def _verified_text(info: dict) -> str:
    done = f"{info['frames_verified']} of {info['frames']} frames"
    if info["damaged"]:
        return f"{done}; damaged: {info['damaged']}"
    if not info["checksums"]:
        return f"{done} (read back; this file has no checksums: an earlier pbf wrote it)"
    return f"{done} (checksums)"


def _json_list(text) -> list:
    import json
    try:
        value = json.loads(text)
    except (TypeError, ValueError):
        return []
    return [str(v) for v in value] if isinstance(value, list) else []


def _end_time(scene: dict):
    sim = scene.get("simulation", {}) if isinstance(scene, dict) else {}
    try:
        return _number(float(sim["steps"]) * float(sim["dt"]))
    except (KeyError, TypeError, ValueError):
        return None


def format_info(info: dict) -> str:
    """``pbf info`` in words."""
    expected = info["frames_expected"]
    frames = f"{info['frames']}" + (f" of {expected}" if expected is not None else "")
    state = info["state"]
    if state == "interrupted":
        state = f"interrupted at frame {info['interrupted_at_frame']}"
        if info["message"]:
            state += f": {info['message']}"
    resumable = None
    if info["resumable"]:  # a command to paste: every word quoted for the shell
        command = ["pbf", "run", "--resume", "-o", str(info["path"]),
                   info["scene_source"] or "SCENE"]
        for override in info["scene_overrides"]:
            command += ["--set", override]
        resumable = "             resumable: " + " ".join(shlex.quote(w) for w in command)
    t = info["time"]
    lines = [
        f"trajectory   {info['path']}",
        f"scene        {info['scene']} ({info['scene_source'] or 'no source'})"
        + (f", overrides {' '.join(info['scene_overrides'])}" if info["scene_overrides"] else ""),
        f"particles    {_particles_text(info)}",
        f"backend      {info['backend']} on {info['device']}, {info['precision']}, "
        f"pbf {info['software_version']}",
        f"frames       {frames}" + (f", t = {t:g} s" if t is not None else ""),
        f"verified     {_verified_text(info)}",
        f"state        {state}",
    ]
    if resumable:
        lines.append(resumable)
    if info["metrics"]:
        lines.append("metrics      " + "first / last / min / max")
        for name, m in info["metrics"].items():
            if name in ("time", "step"):
                continue
            percent = name.endswith("density_error")  # a fraction, shown as pbf run shows it
            vals = " / ".join("-" if m[k] is None else f"{100 * m[k]:.3g} %" if percent
                              else f"{m[k]:.4g}" for k in ("first", "last", "min", "max"))
            lines.append(f"  {name:<20} {vals}")
    return "\n".join(one_line(line) for line in lines)  # the file's text printed, never run

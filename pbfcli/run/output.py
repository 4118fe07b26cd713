"""Where a run's trajectory goes, and the refusals of a path it must not write."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from ..errors import InputError
from ..files import refuse_link
from ..scene import Scene

#: the suffixes of a trajectory file (HDF5; .vtkhdf is the one ParaView gives VTKHDF)
TRAJECTORY_SUFFIXES = (".h5", ".hdf5", ".hdf", ".vtkhdf")


def output_path(scene: Scene, output: str | Path | None = None) -> Path:
    """-o if given, else ``output.path``, else the scene's name + .h5 in the current folder.

    ``-o`` and ``--set output.path=...`` are the user's own choice and may name any file. An
    ``output.path`` written inside the scene file is content (scenes get shared): it must be a
    relative path without ``..``, and it is taken relative to the current folder, never to the
    scene's folder, so a scene cannot make pbf write outside where it is run.
    """
    if output:
        return _trajectory_suffix(_no_nul(Path(output), "-o"), "-o")
    chosen = scene.get("output.path")
    if chosen:
        from_user = any(o.split("=", 1)[0].strip() == "output.path" for o in scene.overrides)
        path = _trajectory_suffix(_no_nul(Path(chosen), "output.path"), "output.path")
        if not from_user:
            inside_current_folder(path, f"output.path = {chosen!r}", "pass -o to write "
                                  "elsewhere")
        return path
    return Path(f"{scene.name}.h5")


def _trajectory_suffix(path: Path, what: str) -> Path:
    if path.suffix.lower() not in TRAJECTORY_SUFFIXES:
        shown = repr(path.suffix) if path.suffix else "no suffix"
        raise InputError(f"{what} {str(path)!r}: {shown} is not an HDF5 trajectory's suffix; "
                         f"use {', '.join(TRAJECTORY_SUFFIXES)}")
    return path


def _no_nul(path: Path, what: str) -> Path:
    if "\0" in str(path):
        raise InputError(f"{what} {str(path)!r}: a path may not hold a NUL byte")
    return path


def inside_current_folder(path: Path, what: str, hint: str) -> Path:
    """Refuse a path, named by a file's content (a scene, a sweep), that leads outside the
    current folder: absolute, through '..', or through a symbolic link that points away."""
    here = Path.cwd().resolve()
    if path.is_absolute() or ".." in path.parts or here not in (here / path).resolve().parents:
        raise InputError(f"{what}: a file may only name a path inside the current folder (no "
                         f"absolute path, no '..', no link out of it); {hint}")
    return path


def check_output_path(path: Path, overwrite: bool) -> Path:
    """Refuse, before any work, an output the run could not write or would clobber."""
    check_output_folder(path)
    if path.is_dir():
        raise InputError(f"output {str(path)!r} is a folder; give a file name such as out.h5")
    if path.exists() and not overwrite:
        raise InputError(f"output {str(path)!r} exists; pass --overwrite to replace it")
    refuse_link(path)  # --overwrite replaces this file, never the one a link points to
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"output {str(path)!r} exists and is not writable")
    return path


def check_output_folder(path: Path) -> None:
    """Refuse an output whose folder is missing or not writable."""
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
    try:  # a real probe: os.access says yes to root even on a read-only file system
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise InputError(f"output {str(path)!r}: folder {str(folder)!r} is not writable "
                         f"({exc.strerror or exc})") from None

"""The arguments of a render that are checked before any work: frames, image size, frame rate."""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..scene import MAX_IMAGE_SIDE, MIN_IMAGE_SIDE  # the scene's render.size shares the range
MAX_FPS = 240


def parse_frames(spec, n_frames: int) -> range:
    """Frame indices from ``a:b:c`` (Python slice semantics, negatives from the end) or ``k``.

    Unlike a Python slice, an explicit start or stop beyond the trajectory is an error, and so is
    an empty selection.
    """
    if n_frames <= 0:
        raise InputError("the trajectory has no complete frames")
    if spec is None or (isinstance(spec, str) and spec.strip() in ("", ":", "::")):
        return range(n_frames)
    if isinstance(spec, range):
        spec = slice(spec.start, spec.stop, spec.step)
    if isinstance(spec, (int, np.integer)):
        k = int(spec)
        if not -n_frames <= k < n_frames:
            raise InputError(f"--frames {k}: out of range, the trajectory has {n_frames} frames "
                             f"(0..{n_frames - 1})")
        return range(k % n_frames, k % n_frames + 1)
    if isinstance(spec, slice):
        parts = [spec.start, spec.stop, spec.step]
        text = ":".join("" if p is None else str(p) for p in parts)
    else:
        text = str(spec).strip()
        pieces = text.split(":")
        if len(pieces) == 1:
            try:
                return parse_frames(int(pieces[0]), n_frames)
            except ValueError:
                raise InputError(f"--frames {text!r}: expected a frame number or a:b:c "
                                 "(Python slice of integers)") from None
        if len(pieces) > 3:
            raise InputError(f"--frames {text!r}: expected a:b:c (Python slice of integers)")
        try:
            parts = [int(p) if p.strip() else None for p in pieces] + [None] * (3 - len(pieces))
        except ValueError:
            raise InputError(f"--frames {text!r}: expected a:b:c (Python slice of integers)") \
                from None
    start, stop, step = parts
    if step == 0:
        raise InputError(f"--frames {text!r}: the step must not be 0")
    for name, value in (("start", start), ("stop", stop)):
        if value is not None and not -n_frames <= value <= n_frames:
            raise InputError(f"--frames {text!r}: {name} {value} is out of range, the trajectory "
                             f"has {n_frames} frames (0..{n_frames - 1})")
    chosen = range(n_frames)[slice(start, stop, step)]
    if len(chosen) == 0:
        raise InputError(f"--frames {text!r} selects no frames of the {n_frames} in the trajectory")
    return chosen


def parse_size(size) -> tuple[int, int]:
    """``(w, h)`` from ``"WxH"`` or a pair, each side MIN_IMAGE_SIDE..MAX_IMAGE_SIDE pixels."""
    if isinstance(size, str):
        text = size.strip().lower().replace("\u00d7", "x")
        try:
            w, h = (int(v) for v in text.split("x"))
        except ValueError:
            raise InputError(f"--size {size!r}: expected WIDTHxHEIGHT in pixels, e.g. 1280x720") \
                from None
    else:
        try:
            w, h = (int(v) for v in size)
        except (TypeError, ValueError):
            raise InputError(f"size {size!r}: expected [width, height] in pixels") from None
    if not (MIN_IMAGE_SIDE <= w <= MAX_IMAGE_SIDE and MIN_IMAGE_SIDE <= h <= MAX_IMAGE_SIDE):
        raise InputError(f"size {w}x{h}: each side from {MIN_IMAGE_SIDE} to {MAX_IMAGE_SIDE} px")
    return w, h


def check_fps(fps) -> float:
    """Playback frames per second as a float, 0 < fps <= MAX_FPS."""
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise InputError(f"--fps {fps!r}: expected a number of frames per second") from None
    if not (0 < fps <= MAX_FPS) or not math.isfinite(fps):
        raise InputError(f"--fps {fps:g}: allowed 0 < fps <= {MAX_FPS}")
    return fps

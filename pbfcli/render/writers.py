"""Encoding the pictures: MP4 through imageio-ffmpeg's ffmpeg, GIF and PNG through Pillow; which
of them a path asks for, and whether it can be written, checked before any rendering.

A writer takes one image at a time (``write``, uint8 [height, width, 3]), then ``close()``s
(returning the files written) or ``abort()``s; memory does not grow with the trajectory's length
(a GIF's palette frames excepted: Pillow assembles the file at the end, one byte per pixel per
frame). Each file is written under a new temporary name (:func:`pbfcli.files.temporary_beside`)
and renamed onto its own when complete: a link planted at a name is replaced, never written
through.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..files import refuse_link, temporary_beside
from .offscreen import require

PNG_PATTERN = "frame_{:05d}.png"
GIF_MAX_WIDTH = 640  # a GIF's default width at most: small enough to share, MP4 is full size


def output_format(path, folder: bool = False) -> str:
    """"mp4", "gif", "png" (one file) or "frames" (a folder of numbered PNGs) for ``path``.

    A path written with a trailing slash (``folder``) is a folder whatever its suffix.
    """
    folder = folder or str(path).endswith(("/", os.sep))
    path = Path(path)
    suffix = path.suffix.lower()
    if folder or path.is_dir() or suffix == "":
        return "frames"
    if suffix in (".mp4", ".gif", ".png"):
        return suffix[1:]
    if suffix in (".h5", ".hdf5", ".hdf", ".vtkhdf"):
        raise InputError(f"output {str(path)!r} looks like a trajectory; give a .mp4, .gif, "
                         ".png or a folder")
    raise InputError(f"output {str(path)!r}: unknown kind {suffix!r}; give a .mp4 or .gif file, "
                     "a .png file (one frame) or a folder for numbered PNG frames")


def default_output(trajectory: Path) -> Path:
    """An MP4 beside the trajectory: ``runs/dam.h5`` -> ``runs/dam.mp4``."""
    return trajectory.with_suffix(".mp4")


def check_writable(path: Path, kind: str, trajectory: Path) -> None:
    """Refuse, before any rendering, an output that cannot be written or would clobber input."""
    try:
        if path.exists() and trajectory.exists() and path.resolve() == trajectory.resolve():
            raise InputError(f"output {str(path)!r} is the input trajectory")
    except OSError:
        pass
    folder = path if kind == "frames" else (path.parent if str(path.parent) else Path("."))
    parent = folder.parent if kind == "frames" else folder
    if kind == "frames":
        refuse_link(folder)  # the frames go into this folder, not into one a link names
        if folder.exists() and not folder.is_dir():
            raise InputError(f"output {str(path)!r} exists and is not a folder")
        if not folder.exists() and not parent.is_dir():
            raise InputError(f"output {str(path)!r}: folder {str(parent)!r} does not exist")
    else:
        if not folder.is_dir():
            raise InputError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
        if path.is_dir():
            raise InputError(f"output {str(path)!r} is a folder; give a file name or end it with /")
        if path.exists() and not os.access(path, os.W_OK):
            raise InputError(f"output {str(path)!r} exists and is not writable")
    probe_dir = folder if folder.exists() else parent
    try:  # os.access is no test for root or a read-only file system: try a file for real
        fd, probe = tempfile.mkstemp(prefix=".pbf-render-", dir=probe_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"output {str(path)!r}: folder {str(probe_dir)!r} is not writable "
                         f"({exc.strerror or exc})") from None



class Mp4Writer:
    """An H.264 MP4 through imageio-ffmpeg's ffmpeg, fed one frame at a time."""

    def __init__(self, path: Path, size, fps: float):
        imageio_ffmpeg = require("imageio_ffmpeg")
        self.path, self.size = path, size
        self.tmp = temporary_beside(path)  # ffmpeg (-y) writes over this new file of ours
        self._gen = imageio_ffmpeg.write_frames(
            str(self.tmp), size, fps=float(fps), codec="libx264", quality=None,
            pix_fmt_in="rgb24", pix_fmt_out="yuv420p", macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=["-crf", "20", "-preset", "fast", "-movflags", "+faststart"])
        self._gen.send(None)

    def write(self, img: np.ndarray) -> None:
        self._gen.send(img)

    def close(self) -> list[Path]:
        self._gen.close()
        os.replace(self.tmp, self.path)
        return [self.path]

    def abort(self) -> None:
        try:
            self._gen.close()
        except Exception:
            pass
        self.tmp.unlink(missing_ok=True)


class GifWriter:
    """A looping GIF: each frame quantized as it comes, the file assembled at ``close()``."""

    def __init__(self, path: Path, size, fps: float):
        self.path, self.frames = path, []
        self.duration = max(20, int(round(100.0 / fps)) * 10)  # GIF counts centiseconds
        self.tmp: Path | None = None

    def write(self, img: np.ndarray) -> None:
        Image = require("PIL.Image")
        self.frames.append(Image.fromarray(img).quantize(colors=255,
                                                         method=Image.Quantize.MEDIANCUT,
                                                         dither=Image.Dither.NONE))

    def close(self) -> list[Path]:
        first, rest = self.frames[0], self.frames[1:]
        # Each frame its own median-cut palette (a palette shared by all frames bands the
        # colours visibly), and optimize: Pillow drops the unused palette entries and stores
        # only the rectangle that changed from the frame before; a third of the size here.
        self.tmp = temporary_beside(self.path)
        first.save(self.tmp, format="GIF", save_all=True, append_images=rest,
                   duration=self.duration, loop=0, optimize=True, disposal=1)
        os.replace(self.tmp, self.path)
        return [self.path]

    def abort(self) -> None:
        self.frames = []
        if self.tmp is not None:
            self.tmp.unlink(missing_ok=True)


class PngWriter:
    """Numbered PNGs in a folder (frame_00000.png, ...), or one .png file for one frame."""

    def __init__(self, path: Path, single: bool):
        self.path, self.single, self.files = path, single, []
        if not single:
            path.mkdir(exist_ok=True)
            for old in path.glob("frame_*.png"):  # a shorter re-render leaves no stale frames
                old.unlink()

    def write(self, img: np.ndarray) -> None:
        Image = require("PIL.Image")
        target = self.path if self.single else self.path / PNG_PATTERN.format(len(self.files))
        tmp = temporary_beside(target)
        try:
            Image.fromarray(img).save(tmp, format="PNG", compress_level=3)
            os.replace(tmp, target)  # a frame on disk is always complete
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self.files.append(target)

    def close(self) -> list[Path]:
        return self.files

    def abort(self) -> None:
        pass



def open_writer(kind: str, path: Path, size: tuple[int, int], fps: float):
    """The writer of ``kind`` ("mp4", "gif", "png": one file, "frames": a folder of PNGs)."""
    if kind == "mp4":
        return Mp4Writer(path, size, fps)
    if kind == "gif":
        return GifWriter(path, size, fps)
    return PngWriter(path, single=(kind == "png"))

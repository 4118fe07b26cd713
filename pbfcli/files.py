"""Files pbf creates beside its outputs, made so that a symbolic link planted at a name pbf
uses is never followed.

A file is written under a temporary name that :func:`temporary_beside` creates exclusively
(``O_CREAT | O_EXCL``, which refuses any link, dangling or not) with a random part, in the
output's own folder, and then renamed onto the output's name (a rename replaces a link there,
never the file it points to). :func:`refuse_link` is the check for a name that pbf opens as it
is (a folder it writes into).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import InputError


def temporary_beside(path: str | Path, suffix: str | None = None) -> Path:
    """A new, empty file of this process, ``.NAME.XXXXXXXX.partial.SUFFIX`` beside ``path``
    (``suffix``: the path's own by default, as writers choose the format by it)."""
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{suffix}",
                                dir=path.parent if str(path.parent) else ".")
    os.close(fd)
    return Path(name)


def write_beside(path: str | Path, write, mode: str = "wb", **options) -> Path:
    """Write ``path`` whole or not at all: ``write(file)`` fills a :func:`temporary_beside`
    file opened with ``mode`` (and ``options``, such as ``newline``), which then replaces
    ``path``."""
    path = Path(path)
    tmp = temporary_beside(path)
    try:
        with open(tmp, mode, **options) as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def refuse_link(path: str | Path, what: str = "output") -> Path:
    """``path``, or an InputError if it is a symbolic link (pbf writes the file or folder
    itself, never the one a link points to)."""
    path = Path(path)
    if path.is_symlink():
        raise InputError(f"{what} {str(path)!r} is a symbolic link (to "
                         f"{os.readlink(path)!r}); name the file or folder itself")
    return path

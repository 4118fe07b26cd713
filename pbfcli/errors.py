"""Errors that the CLI turns into one line on stderr and an exit code."""

from __future__ import annotations

import errno


class PbfError(Exception):
    """Base of every error pbf reports to a user (never shown as a traceback)."""

    exit_code = 1


class InputError(PbfError):
    """Bad input: a scene, a flag, a path. Exit code 2, nothing written."""

    exit_code = 2


class SceneError(InputError):
    """A scene key has a value that is not allowed.

    The message names the key, the value and what is allowed, on one line.
    """

    def __init__(self, key: str, value: object, allowed: str, source: str | None = None):
        self.key, self.value, self.allowed, self.source = key, value, allowed, source
        where = f"{one_line(source)}: " if source else ""
        if value is None:  # a key not given: no value to show
            super().__init__(f"{where}{one_line(key)}: {allowed}")
        else:
            super().__init__(f"{where}{one_line(key)} = {toml_value(value)}: {allowed}")


class RunError(PbfError):
    """A failure while running (NaN, write error, out of memory). Exit code 1."""

    exit_code = 1


class BackendUnavailable(InputError):
    """The backend asked for cannot run on this machine."""


def toml_value(value: object, limit: int = 60) -> str:
    """``value`` as a scene file writes it, for a message: true and false, 'text', [1.0, 2.0],
    a table by its keys; cut to ``limit`` characters."""
    text = _toml_text(value, depth=0)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _toml_text(value: object, depth: int) -> str:
    if depth > 8:
        return "..."
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "nothing"
    if isinstance(value, dict):
        if not value:
            return "an empty table"
        keys = [one_line(k) for k in list(value)[:8]]
        more = f" and {len(value) - 8} more" if len(value) > 8 else ""
        return "a table of " + ", ".join(keys) + more
    if isinstance(value, (list, tuple)):
        items = [_toml_text(x, depth + 1) for x in value[:12]]
        return "[" + ", ".join(items + (["..."] if len(value) > 12 else [])) + "]"
    if isinstance(value, int):
        try:
            return str(value)
        except ValueError:  # an integer of more digits than Python prints
            return "<a number too long to print>"
    return one_line(repr(value))


def plural(count: int, noun: str) -> str:
    """``1 particle``, ``2 particles``, ``16,000 particles``."""
    return f"{count:,} {noun}{'' if count == 1 else 's'}"


def one_line(text: str) -> str:
    """``text`` as one printable line: control characters (newlines, terminal escapes) escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


#: what an operating system's refusal of a write likely means, by errno
_ERRNO_CAUSES = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is used up",
    errno.EFBIG: "the file is larger than the file system (or the file-size limit, ulimit -f) "
                 "allows",
    errno.EACCES: "no permission to write the file",
    errno.EPERM: "no permission to write the file",
    errno.EROFS: "the file system is read-only",
    errno.EIO: "an I/O error of the disk or file system",
}


def errno_cause(code: int | None) -> str:
    """``likely cause: ...`` for a failed write of system error ``code``."""
    cause = _ERRNO_CAUSES.get(code or 0)
    if cause is None:
        name = errno.errorcode.get(code or 0)
        cause = f"the file system refused the write ({name})" if name else \
            "the disk is full or the file system failed"
    return f"likely cause: {cause}"

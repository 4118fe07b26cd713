"""Errors that the CLI turns into one line on stderr and an exit code."""

from __future__ import annotations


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
        shown = _short(value)
        super().__init__(f"{where}{one_line(key)} = {shown}: {allowed}")


class RunError(PbfError):
    """A failure while running (NaN, write error, out of memory). Exit code 1."""

    exit_code = 1


class BackendUnavailable(InputError):
    """The backend asked for cannot run on this machine."""


def _short(value: object, limit: int = 60) -> str:
    try:
        text = repr(value)
    except RecursionError:
        return "<nested too deeply>"
    except ValueError:  # an integer of more digits than Python prints
        return "<a number too long to print>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def one_line(text: str) -> str:
    """``text`` as one printable line: control characters (newlines, terminal escapes) escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))

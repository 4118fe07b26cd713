"""Work for :func:`pbfcli.trajectory.repair.isolated` in the tests: functions importable by name,
as the helper interpreter that runs them needs."""

from __future__ import annotations

import os
import signal
import time

from pbfcli.trajectory.repair import in_isolated_child, progress


def where() -> tuple[int, bool]:
    """(pid, whether it is an isolated helper) of the process running it."""
    return os.getpid(), in_isolated_child()


def big(size: int) -> dict:
    return {"big": b"x" * size}


def divide(a: float, b: float) -> float:
    return a / b


def crash() -> None:
    os.kill(os.getpid(), signal.SIGSEGV)


def hang(seconds: float) -> None:
    time.sleep(seconds)


def steady(beats: int, seconds: float) -> str:
    """Slow, but says it goes on."""
    for _ in range(beats):
        time.sleep(seconds)
        progress()
    return "done"


def current_folder_and(name: str) -> tuple[str, str | None]:
    return os.getcwd(), os.environ.get(name)

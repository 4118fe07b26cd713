"""The ``pbf`` process: its console script, and what the command sets up in the process it owns
(the library sets none of it). Ctrl-C at any moment, while the command's modules are still
being imported included, ends with one line on stderr and exit 130.
"""

import contextlib
import importlib.util
import os
import signal
import sys
import tempfile


def main() -> None:
    """Run the ``pbf`` command (:mod:`pbfcli.cli`), which is imported here, inside the
    handler of KeyboardInterrupt."""
    try:
        from .cli import main as command

        command()
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C cannot cut this short
        sys.stderr.write("pbf: error: interrupted (SIGINT)\n")
        sys.stderr.flush()
        sys.exit(130)


def _writable(folder: str) -> bool:
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _numba_user_cache_folder() -> str | None:
    """Numba's user-wide cache folder (its appdirs' user_cache_dir), read without importing
    Numba (0.4 s) where it is not imported yet; None without Numba."""
    try:
        if "numba" not in sys.modules:
            spec = importlib.util.find_spec("numba")
            path = os.path.join(spec.submodule_search_locations[0], "misc", "appdirs.py")
            source = importlib.util.spec_from_file_location("_numba_appdirs", path)
            appdirs = importlib.util.module_from_spec(source)
            source.loader.exec_module(appdirs)
        else:
            from numba.misc import appdirs
        return appdirs.user_cache_dir(appname="numba")
    except Exception:  # no Numba, or one without appdirs: the temporary folder decides
        return None


def set_numba_cache_folder() -> None:
    """Give Numba a cache folder for the cpu backend's loops where it has none it can write.

    Numba caches in NUMBA_CACHE_DIR when it is set, else beside the module (the package's
    ``backends/__pycache__``), else in the user's cache folder; where none can be written (a
    read-only install and home) the cpu backend would compile its loops in every run, so pbf
    points NUMBA_CACHE_DIR under the temporary folder: the first run compiles, later ones load.
    An environment variable, inherited by the sweep's worker processes; where Numba is already
    imported its setting is changed too.
    """
    numba = sys.modules.get("numba")
    if os.environ.get("NUMBA_CACHE_DIR") or (numba is not None and numba.config.CACHE_DIR):
        return
    if _writable(os.path.join(os.path.dirname(os.path.abspath(__file__)), "backends",
                              "__pycache__")):
        return
    user = _numba_user_cache_folder()
    if user is not None and _writable(user):
        return
    folder = os.path.join(tempfile.gettempdir(), f"pbfcli-numba-{os.getuid()}")
    os.environ["NUMBA_CACHE_DIR"] = folder
    if numba is not None:
        numba.config.CACHE_DIR = folder


@contextlib.contextmanager
def quiet_abandoned_file_errors():
    """Within: h5py's "Can't decrement id ref count" reports are dropped.

    h5py reports one for every object freed after HDF5 failed to write its file (a full disk,
    :func:`pbfcli.trajectory.abandoned_files`): the failure itself is reported once, as a
    RunError, so these only repeat it. Everything else still reaches the hooks in place before.
    Swaps ``sys.unraisablehook`` and ``sys.excepthook`` (Cython prints unraisable errors through
    the latter) for the duration: each ``pbf`` command runs inside it, and a program of its
    own that owns its process may too; the library never calls it.
    """
    old_unraisable, old_except = sys.unraisablehook, sys.excepthook

    def unraisable(report):
        if "decrement id ref count" not in str(report.exc_value):
            old_unraisable(report)

    def excepthook(kind, value, tb):
        if "decrement id ref count" not in str(value):
            old_except(kind, value, tb)

    sys.unraisablehook, sys.excepthook = unraisable, excepthook
    try:
        yield
    finally:
        sys.unraisablehook, sys.excepthook = old_unraisable, old_except

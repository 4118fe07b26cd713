"""The ``pbf`` console script: Ctrl-C at any moment, while the command's modules are still
being imported included, ends with one line on stderr and exit 130."""

import signal
import sys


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

"""The `cosim` console script: `cosim.cli.main`, with a Ctrl-C during its imports (numpy,
CasADi, Zenoh: up to a second or more on a busy machine) ending in one line and exit code
130 instead of a KeyboardInterrupt traceback. Nothing has been written by then."""

from __future__ import annotations

import sys

EXIT_INTERRUPTED = 130


def main() -> int:
    try:
        from cosim.cli import main as cli_main
    except KeyboardInterrupt:
        print("cosim: interrupted while starting; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    return cli_main()

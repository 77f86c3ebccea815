"""The installed ``geoworld`` console script's entry point (``[project.scripts]``).

The script that pip writes imports its target before calling it, so pointing it at
``geoworld_cli.cli.app:main`` left the import of the whole CLI (Typer, rich, every command
module) outside any handler: a Ctrl-C in the first ~0.3 s printed a KeyboardInterrupt
traceback. This module imports nothing, and :func:`main` imports the CLI inside the handler.
"""

from __future__ import annotations

import sys

INTERRUPTED = "interrupted; rerun the same command to resume\n"


def main() -> None:
    """Import the CLI and run it; a Ctrl-C while importing is exit 130 with one line."""
    try:
        from geoworld_cli.cli.app import main as app_main
    except KeyboardInterrupt:
        sys.stderr.write(INTERRUPTED)
        raise SystemExit(130) from None
    app_main()

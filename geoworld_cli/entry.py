"""The installed ``geoworld`` console script's entry point (``[project.scripts]``).

The script that pip writes imports its target before calling it, so pointing it at
``geoworld_cli.cli.app:main`` left the import of the whole CLI (Typer, rich, every command
module) outside any handler: a Ctrl-C in the first ~0.3 s printed a KeyboardInterrupt
traceback. This module imports nothing, and :func:`main` imports the CLI inside the handler.
"""

from __future__ import annotations

import os
import sys

INTERRUPTED = "interrupted; rerun the same command to resume\n"
#: Set by ``geoworld sweep --jobs N`` to its pid for the stage processes it starts: they die
#: with it (a ``kill -9`` of the sweep leaves no stage running on).
DIE_WITH_PARENT_ENV = "GEOWORLD_DIE_WITH_PARENT"


def die_with_parent() -> None:
    """When :data:`DIE_WITH_PARENT_ENV` names this process's parent: ask the kernel (Linux
    ``prctl(PR_SET_PDEATHSIG, SIGKILL)``) to kill this process when the parent dies, and exit
    at once if it has died already (then this process was re-parented). The variable is
    removed, so processes this one starts are not tied to the sweep."""
    parent = os.environ.pop(DIE_WITH_PARENT_ENV, None)
    if not parent:
        return
    from geoworld_cli.world.workers import tie_to_parent  # standard library only

    tie_to_parent(int(parent) if parent.isdigit() else -1)  # not a pid: no parent matches


def main() -> None:
    """Import the CLI and run it; a Ctrl-C while importing is exit 130 with one line."""
    try:
        die_with_parent()
        from geoworld_cli.cli.app import main as app_main
    except KeyboardInterrupt:
        sys.stderr.write(INTERRUPTED)
        raise SystemExit(130) from None
    app_main()

"""``python -m geoworld_cli`` (also what ``torchrun -m geoworld_cli`` runs)."""

import sys

try:
    from geoworld_cli.cli.app import main
except KeyboardInterrupt:  # Ctrl-C while the CLI itself is still importing
    sys.stderr.write("interrupted; rerun the same command to resume\n")
    raise SystemExit(130) from None

if __name__ == "__main__":
    main()

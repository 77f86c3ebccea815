"""``python -m geoworld_cli`` (also what ``torchrun -m geoworld_cli`` runs)."""

from geoworld_cli.entry import main

if __name__ == "__main__":
    main()

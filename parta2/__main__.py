"""``python -m parta2`` (also what ``torchrun -m parta2 train ...`` runs)."""

import sys

from parta2.cli import main

if __name__ == "__main__":  # not when imported (e.g. by a spawned child given this file)
    sys.exit(main())

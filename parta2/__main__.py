"""``python -m parta2`` (also what ``torchrun -m parta2 train ...`` runs)."""

import sys

from parta2.cli import main

if __name__ == "__main__":  # not when spawn imports it as __mp_main__ (engine.launch)
    sys.exit(main())

"""``python -m parta2`` (also what ``torchrun -m parta2 train ...`` runs)."""

import sys

from parta2.cli import main

sys.exit(main())

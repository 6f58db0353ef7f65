import sys
from pathlib import Path

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # opc_harness
    sys.path.insert(0, _HERE)

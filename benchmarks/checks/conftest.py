"""The checks import ``benchmarks.research`` as a package from the repository root (``benchmarks/``
itself must not be on sys.path: ``benchmarks/hil.py`` would shadow the ``hil`` package)."""
import sys
from pathlib import Path

ROOT = str(Path(__file__).resolve().parents[2])
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

"""The lab tests' fixtures: the library tests' synthetic data (``tests/library/_synthetic.py``)
are importable here too, so the two suites build them in one place."""

import sys
from pathlib import Path

LIBRARY_TESTS = str(Path(__file__).resolve().parents[1] / "library")
if LIBRARY_TESTS not in sys.path:
    sys.path.insert(0, LIBRARY_TESTS)

from _synthetic import wall_check  # noqa: E402, F401  (a fixture)

"""The library tests' fixtures; the data they are built from are in ``_synthetic.py``."""

from _synthetic import wall_check  # noqa: F401  (a fixture, here for every test module)

"""Shipped problem and scenario files, installed as ``occtoolbox.problems``."""

from importlib import resources
from pathlib import Path


def path(name: str) -> Path:
    """Path of a shipped file, e.g. ``path('multi_vehicle_intercept.toml')``."""
    return Path(str(resources.files(__name__).joinpath(name)))

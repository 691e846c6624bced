"""Solver backends, installed as ``occtoolbox.solvers``. Importing this package registers them."""

from . import kolmogorov, mca_pi, mca_vi  # noqa: F401  (registration side effect)

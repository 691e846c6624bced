"""Solver backends, installed as ``occtoolbox.solvers``. Importing this package registers them.

Optional dependencies (casadi, cvxpy) are imported inside the backends' ``solve`` methods only.
"""

from . import casadi_mintime, kolmogorov, mca_lp, mca_pi, mca_vi, otf  # noqa: F401  (registration)

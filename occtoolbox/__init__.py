"""occtoolbox: stochastic optimal feedback control with Markov chain approximations.

Define a segment problem (in a TOML file or in Python), solve its HJB equation for a lookup-table
controller and its backward Kolmogorov equation for the expected time to target, and switch among
many such controllers with the Markov-inequality rule of Theorem 1.
"""

from ._version import __version__
from .core import kernel_cache  # noqa: F401  (first: it tells numba where the kernels' machine code goes)

# isort: split
from .chains.chain import MarkovChain, build_chain
from .definition.dynamics import SDE, ControlSet
from .definition.grid import Axis, Grid
from .definition.problem import Costs, SegmentProblem, SolverSettings
from .definition.problem_file import load_problem, problem_from_dict
from .definition.scheme import Scheme
from .definition.sets import Box, HalfSpace
from .errors import (
    AccuracyWarning,
    ArgumentError,
    ControllerFileError,
    ConvergenceError,
    ConvergenceWarning,
    DimensionError,
    DynamicsError,
    MissingDependencyError,
    OcctError,
    OutputExistsError,
    OutputPathError,
    ProblemFileError,
    ResourceError,
    SolverNotFoundError,
    UnusableResultError,
)
from .intercept import Pose, Scenario, SimulationOptions, check_fleet, load_fleet, load_scenario, simulate
from .solving.options import MinTimeOptions, SolveOptions
from .solving.registry import (
    HJBSolver,
    MinTimeSolver,
    PolicySolver,
    Solver,
    available_solvers,
    get_solver,
    register,
)
from .solving.result import SolveResult
from .solving.segment import SegmentController, solve_segment
from .supervision.bounds import conservative_switch_bound, switch_bound
from .supervision.supervisor import SwitchingSupervisor
from .verification.closed_loop import closed_loop, closed_loop_paths
from .verification.convergence import grid_convergence

__all__ = [
    "SDE",
    "AccuracyWarning",
    "ArgumentError",
    "Axis",
    "Box",
    "ControlSet",
    "ControllerFileError",
    "ConvergenceError",
    "ConvergenceWarning",
    "Costs",
    "DimensionError",
    "DynamicsError",
    "Grid",
    "HJBSolver",
    "HalfSpace",
    "MarkovChain",
    "MinTimeOptions",
    "MinTimeSolver",
    "MissingDependencyError",
    "OcctError",
    "OutputExistsError",
    "OutputPathError",
    "PolicySolver",
    "Pose",
    "ProblemFileError",
    "ResourceError",
    "Scenario",
    "Scheme",
    "SegmentController",
    "SegmentProblem",
    "SimulationOptions",
    "SolveOptions",
    "SolveResult",
    "Solver",
    "SolverNotFoundError",
    "SolverSettings",
    "SwitchingSupervisor",
    "UnusableResultError",
    "__version__",
    "available_solvers",
    "build_chain",
    "check_fleet",
    "closed_loop",
    "closed_loop_paths",
    "conservative_switch_bound",
    "get_solver",
    "grid_convergence",
    "load_fleet",
    "load_problem",
    "load_scenario",
    "problem_from_dict",
    "register",
    "simulate",
    "solve_segment",
    "switch_bound",
]

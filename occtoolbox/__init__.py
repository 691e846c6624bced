"""occtoolbox: stochastic optimal feedback control with Markov chain approximations.

Define a segment problem (in a TOML file or in Python), solve its HJB equation for a lookup-table
controller and its backward Kolmogorov equation for the expected time to target, and switch among
many such controllers with the Markov-inequality rule of Theorem 1.
"""

from ._version import __version__
from .chain import MarkovChain, build_chain
from .dynamics import SDE, ControlSet
from .errors import (
    ArgumentError,
    ControllerFileError,
    ConvergenceError,
    ConvergenceWarning,
    DimensionError,
    DynamicsError,
    OcctError,
    OutputExistsError,
    OutputPathError,
    ProblemFileError,
    ResourceError,
    SolverNotFoundError,
    UnusableResultError,
)
from .grid import Axis, Grid
from .intercept import Pose, Scenario, SimulationOptions, check_fleet, load_fleet, load_scenario, simulate
from .problem import Costs, SegmentProblem, SolverSettings
from .problem_file import load_problem, problem_from_dict
from .registry import Solver, available_solvers, get_solver, register
from .result import SolveResult
from .scheme import Scheme
from .segment import SegmentController, solve_segment
from .sets import Box, HalfSpace
from .supervisor import SwitchingSupervisor, conservative_switch_bound, switch_bound


def __getattr__(name):
    # SolveOptions lives with the backends; expose it lazily to keep import order simple.
    if name == "SolveOptions":
        from .solvers.common import SolveOptions

        return SolveOptions
    raise AttributeError(name)


__all__ = [
    "SDE",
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
    "HalfSpace",
    "MarkovChain",
    "OcctError",
    "OutputExistsError",
    "OutputPathError",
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
    "conservative_switch_bound",
    "get_solver",
    "load_fleet",
    "load_problem",
    "load_scenario",
    "problem_from_dict",
    "register",
    "simulate",
    "solve_segment",
    "switch_bound",
]

"""The paper's application (section 4): a Dubins pursuer intercepting one of N ground vehicles.

Everything specific to the intercept lives in this package, apart from the generic core (problem,
chain, solvers, controller, supervisor):

- :mod:`.scenario`: poses, scenarios and their TOML files;
- :mod:`.simulate`: the vectorised Monte Carlo with the switching supervisor;
- :mod:`.kernels`: its numba kernels;
- :mod:`.figures`: Figs. 3-6;
- :mod:`.reproduce`: the section 4 study behind ``occtoolbox reproduce``.
"""

from .scenario import MAX_STEPS, MAX_WORK, Pose, Scenario, SimulationOptions, load_scenario
from .simulate import (
    REQUIRED_PARAMETERS,
    Fleet,
    SimulationResult,
    check_fleet,
    histogram_ci,
    load_fleet,
    relative_state,
    simulate,
    wrap_angle,
)

__all__ = [
    "MAX_STEPS",
    "MAX_WORK",
    "REQUIRED_PARAMETERS",
    "Fleet",
    "Pose",
    "Scenario",
    "SimulationOptions",
    "SimulationResult",
    "check_fleet",
    "histogram_ci",
    "load_fleet",
    "load_scenario",
    "relative_state",
    "simulate",
    "wrap_angle",
]

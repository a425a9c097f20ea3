"""formsim: formation control with obstacle avoidance for second-order multi-agent systems.

Implements Wang & Li, *Formation Control and Obstacle Avoidance for a Class of
Second-Order Multiagent Systems with Directed Topology*, Math. Probl. Eng. 2020.
"""

from . import _moved
from .errors import FormsimError, FormsimTypeError, FormsimWarning, ScenarioError
from .model.formation import Formation
from .model.graph import Graph
from .model.obstacles import Obstacle
from .model.potentials import LogInverse, LogInverseSquare, UserKernel
from .protocols import PaperProtocol, UserLaw
from .protocols.build import build_protocol
from .results import BatchResult, Result
from .scenario import Scenario, builtin_names, load_scenario, scenario_from_dict
from .simulate import simulate, simulate_batch

__version__ = "0.1.0"


def value_and_grad(scenario, metric: str = "formation_error", wrt=("protocol.a",)):
    """The metric of the scenario's run and its derivative with respect to each key,
    through the whole run (the JAX engine, the optional extra ``formsim[jax]``; see
    :func:`formsim.backends.jax_engine.value_and_grad`)."""
    from .backends.jax_engine import value_and_grad as _value_and_grad

    return _value_and_grad(scenario, metric, wrt)


_moved.install()

__all__ = [
    "FormsimError",
    "FormsimTypeError",
    "FormsimWarning",
    "ScenarioError",
    "Graph",
    "Formation",
    "Obstacle",
    "LogInverseSquare",
    "LogInverse",
    "UserKernel",
    "PaperProtocol",
    "UserLaw",
    "Scenario",
    "load_scenario",
    "scenario_from_dict",
    "builtin_names",
    "simulate",
    "simulate_batch",
    "build_protocol",
    "Result",
    "BatchResult",
    "value_and_grad",
]

"""formsim: formation control with obstacle avoidance for second-order multi-agent systems.

Implements Wang & Li, *Formation Control and Obstacle Avoidance for a Class of
Second-Order Multiagent Systems with Directed Topology*, Math. Probl. Eng. 2020.
"""

from .errors import FormsimError, FormsimWarning, ScenarioError
from .formation import Formation
from .graph import Graph
from .obstacles import Obstacle
from .potentials import LogInverse, LogInverseSquare, UserKernel
from .protocols import PaperProtocol
from .results import BatchResult, Result
from .scenario import Scenario, builtin_names, load_scenario
from .simulate import build_protocol, simulate, simulate_batch

__version__ = "0.1.0"

__all__ = [
    "FormsimError",
    "FormsimWarning",
    "ScenarioError",
    "Graph",
    "Formation",
    "Obstacle",
    "LogInverseSquare",
    "LogInverse",
    "UserKernel",
    "PaperProtocol",
    "Scenario",
    "load_scenario",
    "builtin_names",
    "simulate",
    "simulate_batch",
    "build_protocol",
    "Result",
    "BatchResult",
]

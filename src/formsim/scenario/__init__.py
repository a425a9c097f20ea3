"""Scenarios: the validated model of one simulation, its schema, and its TOML files.

``model``: :class:`Scenario` and its sections, built by :func:`scenario_from_dict`;
``schema``: the allowed keys and dotted overrides; ``files``: TOML load and dump,
built-ins (``builtins/*.toml``).
"""

from .files import builtin_names, builtin_text, load_scenario, read_source
from .model import (
    Actuator,
    ProtocolConfig,
    Reference,
    Scenario,
    TimeConfig,
    check_start,
    scenario_from_dict,
)
from .schema import SCHEMA, set_dotted

__all__ = [
    "Scenario",
    "TimeConfig",
    "ProtocolConfig",
    "Actuator",
    "Reference",
    "load_scenario",
    "scenario_from_dict",
    "builtin_names",
    "builtin_text",
    "read_source",
    "set_dotted",
    "check_start",
    "SCHEMA",
]

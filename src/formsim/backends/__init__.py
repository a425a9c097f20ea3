"""Compiled engines and the choice among them.

``dense``: the all-pairs right-hand side of the paper protocol (and, from ``rivals``,
of the linear-consensus and Olfati-Saber laws) fused with the RK4 and DP5(4) loops,
events and sampling (numba). ``sparse``: large swarms on a CSR
neighbour graph with an obstacle cell list (numba). The numpy reference path
(:mod:`formsim.dynamics` with :mod:`formsim.integrate`) is the readable twin of
``dense``. This module holds the one support check that decides which runs.
Importing it does not import numba.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..errors import FormsimError

if TYPE_CHECKING:
    from ..scenario import Scenario

__all__ = [
    "BACKENDS",
    "COMPILED_PROTOCOLS",
    "compiled_supported",
    "select_backend",
    "compile_count",
]

BACKENDS = ("auto", "numba", "numpy")
#: The protocols the dense engine compiles (``dense.LAW_CODES``; without ``+cbf``).
COMPILED_PROTOCOLS = ("paper", "linear-consensus", "olfati-saber")


def compiled_supported(scenario: Scenario) -> str | None:
    """``None`` if the numba backend runs this scenario, else the reason it cannot."""
    p = scenario.protocol
    if p.cbf:
        return "the CBF safety filter"
    if p.base not in COMPILED_PROTOCOLS:
        return f"protocol {p.name!r} (only {', '.join(map(repr, COMPILED_PROTOCOLS))} are compiled)"
    if scenario.actuator.u_max is not None:
        return "actuator saturation"
    if not isinstance(p.kernel, str):
        return "a user kernel"
    if scenario.time.method not in ("rk4", "dopri5"):
        return f"method {scenario.time.method!r} (only rk4 and dopri5 are compiled)"
    return None


def select_backend(scenario: Scenario, backend: str) -> str:
    if backend not in BACKENDS:
        raise FormsimError("backend", f"({backend!r}) must be one of {', '.join(BACKENDS)}")
    if backend == "numpy":
        return "numpy"
    why = compiled_supported(scenario)
    if why is None:
        return "numba"
    if backend == "numba":
        raise FormsimError(
            "backend", f"the numba backend does not support {why}; use backend='numpy' or 'auto'"
        )
    return "numpy"


def compile_count(dispatcher) -> tuple[int, int]:
    """``(loaded from cache, compiled)`` signature counts of a numba dispatcher so far."""
    stats = dispatcher.stats
    return sum(stats.cache_hits.values()), sum(stats.cache_misses.values())

"""Compiled engines and the choice among them.

``dense``: the paper protocol's all-pairs right-hand side fused with the RK4 and
DP5(4) loops, events and sampling (numba). ``sparse``: large swarms on a CSR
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

__all__ = ["BACKENDS", "compiled_supported", "select_backend", "compile_count"]

BACKENDS = ("auto", "numba", "numpy", "sparse")


def compiled_supported(scenario: Scenario) -> str | None:
    """``None`` if the numba backend runs this scenario, else the reason it cannot."""
    p = scenario.protocol
    if p.name != "paper":
        return f"protocol {p.name!r} (only 'paper' is compiled)"
    if scenario.actuator.u_max is not None:
        return "actuator saturation"
    if not isinstance(p.kernel, str):
        return "a user kernel"
    if scenario.time.method not in ("rk4", "dopri5"):
        return f"method {scenario.time.method!r} (only rk4 and dopri5 are compiled)"
    return None


def select_backend(scenario: Scenario, backend: str) -> str:
    """The engine that runs ``scenario`` when ``backend`` is asked for.

    A scenario stored sparsely (:attr:`Scenario.sparse`) runs on ``"sparse"`` (the only
    engine that reads its CSR graph); ``"sparse"`` is refused for any other scenario.
    """
    if backend not in BACKENDS:
        raise FormsimError("backend", f"({backend!r}) must be one of {', '.join(BACKENDS)}")
    if getattr(scenario, "sparse", False):
        if backend in ("auto", "sparse"):
            return "sparse"
        raise FormsimError(
            "backend",
            f"({backend!r}) this scenario is stored sparsely (more than 1000 agents on a kNN "
            "graph), which only the sparse engine runs; use backend='auto' or 'sparse'",
        )
    if backend == "sparse":
        raise FormsimError(
            "backend",
            "the sparse engine runs only scenarios stored sparsely (more than 1000 agents, "
            "graph.knn, formation.pairs = 'graph'); use backend='auto'",
        )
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

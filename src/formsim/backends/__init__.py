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

BACKENDS = ("auto", "numba", "numpy", "sparse", "jax")
#: The protocols the dense engine compiles (``dense.LAW_CODES``), each also with ``+cbf``.
COMPILED_PROTOCOLS = ("paper", "linear-consensus", "olfati-saber")


def compiled_supported(scenario: Scenario) -> str | None:
    """``None`` if the numba backend runs this scenario, else the reason it cannot.

    Compiled: the paper protocol (eq. 16) with a named kernel or a
    :class:`~formsim.model.potentials.UserKernel` whose ``ds`` numba compiles, with or
    without actuator saturation (``u_max``), the rival laws, each with or without the CBF
    safety filter (``+cbf``, :func:`formsim.backends.filters.cbf_block`), methods rk4 and
    dopri5. A user kernel is
    compiled here, once per callable (:func:`formsim.backends.filters.user_kernel`), and a
    user law's kernel once per class, checked against its ``control`` on the scenario's
    test states at every call (:func:`formsim.backends.user_law.check_law`).
    """
    p = scenario.protocol
    from ..protocols.user import is_user_name

    if is_user_name(p.base):  # compiled with its kernel, once checked against its control
        why = _law_unsupported(scenario)
        if why is not None:
            return why
    elif p.base not in COMPILED_PROTOCOLS:
        return f"protocol {p.name!r} (only {', '.join(map(repr, COMPILED_PROTOCOLS))} are compiled)"
    if not isinstance(p.kernel, str):
        why = _kernel_unsupported(p.kernel)
        if why is not None:
            return why
    if scenario.time.method not in ("rk4", "dopri5"):
        return f"method {scenario.time.method!r} (only rk4 and dopri5 are compiled)"
    return None


def _law_unsupported(scenario) -> str | None:
    """Why the compiled backend cannot run a user law (no kernel, numba cannot compile
    it, or it disagrees with its numpy ``control``), or None
    (:func:`formsim.backends.user_law.law_fields`)."""
    from .user_law import law_fields  # imports numba; compiles the law once per class

    try:
        law_fields(scenario)
    except NotImplementedError as exc:
        return str(exc)
    return None


def _kernel_unsupported(kernel) -> str | None:
    """Why the compiled backend cannot run a kernel object, or None."""
    from ..model.potentials import KERNELS, UserKernel

    if type(kernel) is KERNELS.get(getattr(kernel, "name", None)):
        return None  # a named kernel's instance: its code
    if not isinstance(kernel, UserKernel):
        return f"kernel {kernel!r} (a Kernel subclass; wrap its value and ds in a UserKernel)"
    from .filters import user_kernel  # imports numba; compiles the user's ds once

    try:
        user_kernel(kernel)
    except NotImplementedError as exc:
        return str(exc)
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
    if backend == "jax":  # the differentiable engine; it refuses what it does not run
        from .jax_engine import prepare

        prepare(scenario)
        return "jax"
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

"""Up-front limits on a run's memory and, on the numpy path, its work.

A scenario is refused before anything is allocated when the run it describes would
need more memory than :func:`memory_budget` allows, or (on the numpy reference path)
more pair evaluations than :func:`work_budget` allows. Both are estimates from the sizes
alone, stated in the error message with their parts, so a refusal says what to shrink.

Memory (bytes, float64 = 8 bytes; ``n`` agents in ``d`` dimensions, ``T`` output samples,
``m`` obstacles)::

    pairwise  8 (3 d + 1) n² B   the pair arrays of the stored samples: the control terms,
                                 V and the metrics are evaluated over blocks of B samples,
                                 B = min(T, max(1, PAIR_BLOCK_BYTES // (8 n² d)))
    series    8 (8 + 2 m) n d T  x, v, u, u_nominal, the u terms and the solver's copy
    dense     8 · 6 n²           adjacency, Laplacian, h and the formation law's masks
    jacobian  8 · 4 (2 n d)²     implicit scipy methods (Radau, BDF, LSODA): J and its LU

The coefficients are fitted to the tracemalloc peak of ``simulate``: over n = 4-1,000,
T = 2-30,001, d = 2 and 3, the measured peak was 0.67-0.98 of the estimate (0.98 where the
pair arrays dominate), so the estimate is an upper bound (``tests/test_hardening_inputs.py``
checks one case). The packaging (:func:`formsim.simulate.simulate`) and the metrics
(:mod:`formsim.metrics`) evaluate their pair arrays over blocks of samples of at most
:data:`PAIR_BLOCK_BYTES`, which both read from here.

Work (numpy path only; the compiled backend is not limited)::

    pair evaluations = n² × evaluations per step × steps (+ 2 n d per Jacobian)

with one step per output interval (``rk4`` takes exactly that many; the adaptive methods
took about a tenth as many on paper-b) and the evaluations per step of
:data:`EVALUATIONS_PER_STEP`. The numpy right-hand side costs 230-390 ns per pair
(measured, n = 300-2,000, on a loaded 2-core machine), so the default budget of 2e8 is
about a minute.
"""

from __future__ import annotations

import math
import os
import re
from decimal import Decimal

from ..errors import ScenarioError

__all__ = [
    "DEFAULT_MEMORY_BUDGET",
    "DEFAULT_WORK_BUDGET",
    "EVALUATIONS_PER_STEP",
    "PAIR_BLOCK_BYTES",
    "pair_block",
    "IMPLICIT_METHODS",
    "memory_budget",
    "work_budget",
    "output_samples",
    "memory_estimate",
    "check_memory",
    "work_estimate",
    "check_work",
    "STORED_FLOATS_MAX",
    "stored_every",
    "sparse_memory_estimate",
    "check_sparse_memory",
]

#: Default memory budget of one run, bytes (8 GiB); ``FORMSIM_MEMORY_BUDGET`` overrides it.
DEFAULT_MEMORY_BUDGET = 8 * 2**30
#: Default work budget of one run on the numpy path, pair evaluations;
#: ``FORMSIM_WORK_BUDGET`` overrides it.
DEFAULT_WORK_BUDGET = 2e8
#: Bytes that one block of ``(samples, n, n, d)`` float64 pair arrays may take where the
#: packaging and the metrics evaluate them over the stored samples (one sample at least).
PAIR_BLOCK_BYTES = 64 * 2**20


def pair_block(n: int, d: int) -> int:
    """Samples per block of pair arrays: ``max(1, PAIR_BLOCK_BYTES // (8 n² d))``."""
    return max(1, PAIR_BLOCK_BYTES // (8 * n * n * d))


#: Right-hand-side evaluations per step, by method (scipy's implicit methods: per step,
#: without their Jacobians, counted apart).
EVALUATIONS_PER_STEP = {
    "rk4": 4,
    "dopri5": 6,
    "scipy:RK23": 3,
    "scipy:RK45": 6,
    "scipy:DOP853": 12,
    "scipy:Radau": 6,
    "scipy:BDF": 3,
    "scipy:LSODA": 3,
}
#: Methods that form a dense Jacobian of the whole state (by finite differences).
IMPLICIT_METHODS = ("scipy:Radau", "scipy:BDF", "scipy:LSODA")

_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def _env_number(name: str, default: float, unit_suffixes: bool) -> float:
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    pattern = r"([0-9.eE+]+)\s*([kKmMgGtT]?)(i?[bB])?" if unit_suffixes else r"([0-9.eE+]+)()()"
    match = re.fullmatch(pattern, raw)
    try:
        value = float(match.group(1)) * _UNITS[match.group(2).lower()] if match else math.nan
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        example = "8GiB or 8589934592" if unit_suffixes else "2e8"
        raise ScenarioError(
            name, f"(environment variable) {raw!r} is not a positive number; e.g. {example}"
        )
    return value


def memory_budget() -> float:
    """The memory a run may use, bytes: ``FORMSIM_MEMORY_BUDGET`` or 8 GiB.

    The variable takes bytes, or a number with a unit: ``512MiB``, ``8GiB``, ``16G``.
    """
    return _env_number("FORMSIM_MEMORY_BUDGET", DEFAULT_MEMORY_BUDGET, True)


def work_budget() -> float:
    """The pair evaluations a numpy-path run may take: ``FORMSIM_WORK_BUDGET`` or 2e8."""
    return _env_number("FORMSIM_WORK_BUDGET", DEFAULT_WORK_BUDGET, False)


def output_samples(t_final: float, dt: float) -> int | float:
    """The number of output samples, ``ceil(t_final / dt) + 1`` (a float if absurdly many)."""
    ratio = t_final / dt
    if not ratio < 1e15:
        return ratio + 1.0
    return math.ceil(ratio * (1 - 1e-12)) + 1


def _as_float(x: int | float) -> float:
    return float(min(x, 10**300)) if isinstance(x, int) else x


def memory_estimate(
    n: int, d: int, samples: int | float, obstacles: int = 0, method: str = "dopri5"
) -> dict[str, float]:
    """The parts of a run's peak memory, bytes (see the module docstring)."""
    nf, df = _as_float(n), _as_float(d)
    block = min(samples, max(1.0, PAIR_BLOCK_BYTES / (8.0 * nf * nf * df)))
    parts = {
        "pairwise": 8.0 * (3 * df + 1) * nf * nf * block,
        "series": 8.0 * (8 + 2 * obstacles) * nf * df * samples,
        "dense": 8.0 * 6 * nf * nf,
        "jacobian": 8.0 * 4 * (2 * nf * df) ** 2 if method in IMPLICIT_METHODS else 0.0,
    }
    return parts


def size(nbytes: float) -> str:
    """``"7.8 GiB"``: a byte count for messages (any size, even beyond the float range)."""
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if nbytes >= scale:
            value = nbytes / scale
            return f"{value:.3g} {unit}" if math.isfinite(value) else "more than 1e308 bytes"
    return f"{nbytes:.0f} bytes"


def _count(x: int | float) -> str:
    if isinstance(x, int) and x >= 10**15:
        return f"{Decimal(x):.3g}"
    return f"{x:.3g}" if isinstance(x, float) else str(x)


def check_memory(
    n: int,
    d: int,
    samples: int | float,
    obstacles: int,
    method: str,
    *,
    n_key: str = "agents.count",
    extra: float = 0.0,
    extra_key: str = "",
) -> None:
    """Refuse a run whose :func:`memory_estimate` (plus ``extra`` bytes) exceeds the budget.

    The message names the key whose part dominates (``n_key`` for the pair arrays,
    ``time.dt`` for the series, ``time.method`` for a Jacobian, ``extra_key`` for
    ``extra``), the estimate and its parts, and the budget.
    """
    parts = memory_estimate(n, d, samples, obstacles, method)
    if extra:
        parts["batch block"] = extra
    total = sum(parts.values())
    budget = memory_budget()
    if total <= budget:
        return
    worst = max(parts, key=parts.get)
    if worst in ("pairwise", "series"):
        # Both grow with the samples, the pair arrays with n² too: name the output
        # interval when the samples outnumber the pairs, else the agents.
        worst = "series" if samples > n * n else "pairwise"
    key = {
        "pairwise": n_key,
        "dense": n_key,
        "series": "time.dt",
        "jacobian": "time.method",
        "batch block": extra_key,
    }[worst]
    fix = {
        "pairwise": "use fewer agents, or fewer output samples (a larger time.dt)",
        "dense": "use fewer agents",
        "series": "use a larger time.dt or a shorter time.t_final (fewer output samples)",
        "jacobian": "use an explicit method (dopri5, rk4) or fewer agents",
        "batch block": "use a smaller block",
    }[worst]
    detail = ", ".join(f"{name} {size(b)}" for name, b in parts.items() if b)
    raise ScenarioError(
        key,
        f"the run needs {'about ' if math.isfinite(total) else ''}{size(total)} "
        f"({_count(n)} agents in {d}-D, "
        f"{_count(samples)} output samples: {detail}), over the memory budget of "
        f"{size(budget)} (FORMSIM_MEMORY_BUDGET); {fix}",
    )


def work_estimate(n: int, d: int, samples: int | float, method: str) -> float:
    """Pair evaluations of a run on the numpy path (see the module docstring)."""
    nf = _as_float(n)
    steps = max(_as_float(samples) - 1.0, 1.0)
    evals = EVALUATIONS_PER_STEP.get(method, 6) * steps
    if method in IMPLICIT_METHODS:
        evals += 2 * nf * d  # at least one finite-difference Jacobian
    return nf * nf * evals


def check_work(scenario, backend: str = "auto", *, n_key: str = "agents.count") -> None:
    """Refuse a run on the numpy path whose :func:`work_estimate` exceeds the budget.

    ``backend`` is the one :func:`formsim.simulate` is asked for: with ``"auto"`` the run
    is on the numpy path when the compiled backend does not support the scenario.
    """
    from ..backends import compiled_supported

    if backend == "sparse" or getattr(scenario, "sparse", False):
        return  # O(N k) per step (formsim.backends.sparse), not n² pair evaluations
    why = compiled_supported(scenario)
    if backend == "numba" or (backend == "auto" and why is None):
        return
    tc = scenario.time
    samples = output_samples(tc.t_final, tc.dt)
    work = work_estimate(scenario.n, scenario.dim, samples, tc.method)
    budget = work_budget()
    if work <= budget:
        return
    path = (
        f"the numpy path (the compiled backend does not support {why})"
        if why
        else ("the numpy path")
    )
    raise ScenarioError(
        n_key,
        f"{scenario.n} agents on {path} need about {work:.2g} pair evaluations "
        f"({scenario.n}² pairs × {EVALUATIONS_PER_STEP.get(tc.method, 6)} evaluations × "
        f"{_count(max(samples - 1, 1))} steps), over the work budget of {budget:.2g} "
        "(FORMSIM_WORK_BUDGET); use the compiled backend (protocol 'paper' without "
        "saturation, method rk4 or dopri5), fewer agents or fewer output samples",
    )


# -- scenarios stored sparsely (formsim.backends.sparse_run) ---------------------------

#: The most floats a sparse run stores for its trajectory: ``x``, ``v`` and ``u`` at the
#: stored samples, ``3 n d S <= STORED_FLOATS_MAX`` (64 MiB). Beyond it only every
#: :func:`stored_every`-th step is stored (the engine still checks every step).
STORED_FLOATS_MAX = 2**23


def stored_every(n: int, d: int, steps: int) -> int:
    """Store every ``k``-th of ``steps`` RK4 steps so that ``3 n d S <= STORED_FLOATS_MAX``.

    ``S`` counts the initial state, every ``k``-th step and the last one, so
    ``S <= steps // k + 2``; at least the first and the last state are stored.
    """
    cap = max(2, STORED_FLOATS_MAX // (3 * n * d))
    if steps + 1 <= cap:
        return 1
    return max(1, math.ceil(steps / max(1, cap - 2)))


def sparse_memory_estimate(
    n: int, d: int, samples: int | float, k: int, obstacles: int = 0
) -> dict[str, float]:
    """The parts of a sparse run's peak memory, bytes (docs/scenarios.md, "Limits on size").

    ``graph`` 8 · 12 · 2 k n: the symmetric kNN edges (at most ``2 k n``) as the scenario's
    CSR, rows and desired distances, the engine's copies, and the sort keys of the build;
    ``state`` 8 · 12 n d: the state, its next value and the RK4 stages; ``series``
    ``8 · 6 n d S``: ``x``, ``v``, ``u`` and the three terms of the series
    (:func:`formsim.backends.sparse_run.sparse_series`) at the ``S`` stored samples
    (thinned, :func:`stored_every`); ``obstacles`` 8 · 16 m.
    """
    nf, df = _as_float(n), _as_float(d)
    steps = max(_as_float(samples) - 1.0, 1.0)
    cap = max(2.0, STORED_FLOATS_MAX / (3.0 * nf * df))
    stored = min(steps + 1.0, cap + 1.0)
    return {
        "graph": 8.0 * 12 * 2 * k * nf,
        "state": 8.0 * 12 * nf * df,
        "series": 8.0 * 6 * nf * df * stored,
        "obstacles": 8.0 * 16 * obstacles,
    }


def check_sparse_memory(
    n: int, d: int, samples: int | float, k: int, obstacles: int, *, n_key: str = "agents.count"
) -> None:
    """Refuse a sparse run whose :func:`sparse_memory_estimate` exceeds the budget."""
    parts = sparse_memory_estimate(n, d, samples, k, obstacles)
    total = sum(parts.values())
    budget = memory_budget()
    if total <= budget:
        return
    detail = ", ".join(f"{name} {size(b)}" for name, b in parts.items() if b)
    raise ScenarioError(
        n_key,
        f"the sparse run needs about {size(total)} ({_count(n)} agents in {d}-D, {k} "
        f"neighbours: {detail}), over the memory budget of {size(budget)} "
        "(FORMSIM_MEMORY_BUDGET); use fewer agents or a smaller graph.knn",
    )

"""The bare compiled all-pairs kernel: the practical ceiling of case (b).

Only the formation force of the paper's kernel, ``F_i = -Σ_j 2a (s_ij - h²)/s_ij² (x_i - x_j)``
with one desired distance for every pair, positions as a structure of arrays, the
``i`` loop innermost so LLVM vectorises it, and ``prange`` over blocks of ``i`` so that
no two threads write the same ``F``. Nothing else.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, error_model="numpy", parallel=True)
def pair_forces_2d(X, Y, h2, a, FX, FY, nchunks):  # pragma: no cover - compiled
    n = X.shape[0]
    size = (n + nchunks - 1) // nchunks
    for c in prange(nchunks):
        i0 = np.uint64(c * size)
        i1 = np.uint64(min(n, c * size + size))
        for i in range(i0, i1):
            FX[i] = 0.0
            FY[i] = 0.0
        # Unsigned indices and a select at i == j keep the inner loop branch-free, so
        # LLVM vectorises it.
        for j in range(np.uint64(n)):
            xj, yj = X[j], Y[j]
            for i in range(i0, i1):
                dx = X[i] - xj
                dy = Y[i] - yj
                s = dx * dx + dy * dy
                s = 1.0 if i == j else s
                coef = (2.0 * a) * ((s - h2) / (s * s))
                coef = 0.0 if i == j else coef
                FX[i] -= coef * dx
                FY[i] -= coef * dy


def loops_for(call, seconds: float) -> int:
    """How many back-to-back ``call()`` take about ``seconds`` (at least 1), from 10 calls."""
    import time

    t0 = time.perf_counter()
    for _ in range(10):
        call()
    per_call = (time.perf_counter() - t0) / 10
    return max(1, int(seconds / max(per_call, 1e-9)))


def measure(n: int, repeats: int = 5, threads: int | None = None, seconds: float = 0.1) -> float:
    """Seconds per all-pairs evaluation for ``n`` agents (median of ``repeats``).

    Each repeat times about ``seconds`` of back-to-back calls, so that small ``n`` (where a
    call costs microseconds of dispatch) do not take a fixed, large number of calls.
    """
    import time

    import numba

    rng = np.random.default_rng(0)
    X, Y = rng.uniform(0, 10, n), rng.uniform(0, 10, n)
    FX, FY = np.empty(n), np.empty(n)
    nch = 2 * (threads or numba.get_num_threads())  # two chunks per thread balance better
    pair_forces_2d(X, Y, 16.0, 2.5, FX, FY, nch)
    loops = loops_for(lambda: pair_forces_2d(X, Y, 16.0, 2.5, FX, FY, nch), seconds)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(loops):
            pair_forces_2d(X, Y, 16.0, 2.5, FX, FY, nch)
        times.append((time.perf_counter() - t0) / loops)
    return float(np.median(times))

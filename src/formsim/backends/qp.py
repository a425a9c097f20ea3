"""Compiled (numba) exact QP solver and the CBF safety filter built on it.

:func:`qp_solve` is the dual active-set method of Goldfarb & Idnani (1983), the algorithm
quadprog implements, for ``min ½ xᵀHx + qᵀx`` subject to ``G x <= h`` with ``H``
symmetric positive definite. :func:`cbf_filter` mirrors
:meth:`formsim.protocols.filters.CBFFilter._filter` step for step (its rows, shortcut,
live-row rule, closed form, QP, relaxed QP and :meth:`~CBFFilter.within_bounds`), with
:func:`qp_solve` in place of qpsolvers + quadprog. ``tests/test_qp.py`` pins
:func:`qp_solve` to ``quadprog.solve_qp`` and :func:`cbf_filter` to ``CBFFilter._filter``.

The method
----------
With ``H = L Lᵀ`` (Cholesky) and ``J = L⁻ᵀ``, the unconstrained minimum ``x = -H⁻¹q`` is
the start. Each main iteration adds the most violated constraint (violation divided by
the row's norm, as quadprog chooses). With ``d = Jᵀn`` for the new normal ``n = -G_p``
(the constraint read as ``n·x >= -h_p``) and ``Jᵀ N = [R; 0]`` for the active normals
``N``, the primal step is ``z = J₂ d₂`` (the part of ``H⁻¹n`` that keeps the active
constraints) and the dual step ``r = R⁻¹ d₁``. The step length is the smaller of the
full step ``t₂ = -s_p / ‖d₂‖²`` that satisfies constraint ``p`` and the partial step
``t₁ = min u_k / r_k`` (``r_k > 0``) at which an active multiplier reaches zero, whose
constraint is then dropped. ``J`` (stored transposed, so that its columns are rows) and
``R`` are kept up to date with Givens reflections.
A new normal with ``‖d₂‖² <= DEPENDENT_TOL ‖d‖²`` lies in the span of the active normals
(duplicated or linearly dependent rows): only a dual step is possible, and if no
multiplier can move (``t₁`` infinite) the constraints are inconsistent, ``QP_INFEASIBLE``
(but see the second departure below).

Departures from quadprog, for robustness on degenerate problems (quadprog reports
"constraints are inconsistent" for about 30% of the random feasible problems of
``tests/test_qp.py`` with many rows active at their known minimiser; this solver solves
all of them, 6000 drawn, to 3e-13):

- A constraint counts as violated when ``h_i - G_i x < -VIOLATION_TOL (|h_i| + Σ_j
  |G_ij x_j|)``, a few rounding errors of the slack itself, where quadprog takes any
  negative slack: a row duplicating an active one, or a redundant row through the
  solution, is not picked up for its rounding error alone.
- A violated row that depends on the active ones (``n_p = N r``) with no multiplier
  able to move (``r <= 0``) fails by ``δ = -h_p + Σ_k r_k h_k`` on the whole active
  manifold, whatever ``x``. quadprog calls the problem infeasible; here it is infeasible
  only if ``δ > INCONSISTENT_TOL (|h_p| + Σ_k |r_k h_k| + ‖G_p‖ ‖x‖∞)``; otherwise the
  violation is rounding, the row is set aside as implied until a constraint is dropped,
  and its pending multiplier is folded into the active ones (``u_k += u_p r_k``). So a
  problem infeasible by less than about 1e-9 of its terms is solved, violating a row
  by that much.
- The dependence test is relative (quadprog's is ``‖z‖² <= vsmall``, absolute, which is
  the same for unit rows and ``H = I``), and the iterations are capped at
  ``10 (m + nv) + 100`` (``QP_MAX_ITER``); quadprog has no cap.

A zero row with ``h_i >= 0`` always holds and is never picked; one with ``h_i < 0`` makes
the problem infeasible, as in quadprog.

Workspace
---------
Every kernel here allocates nothing: the caller passes float and integer work arrays of
the sizes that :func:`qp_work_size` and :func:`cbf_work_size` return, so the kernels may
be called from code compiled without numba's reference counting (``backends/dense.py``'s
``_HOT``). :func:`solve_dense_qp` and :func:`cbf_workspace` are the Python conveniences.

References
----------
D. Goldfarb and A. Idnani, "A numerically stable dual method for solving strictly convex
quadratic programs", Mathematical Programming 27, 1-33, 1983.
B. A. Turlach and A. Weingessel, quadprog (``solve.QP.f``), the implementation followed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._cache import stamp

__all__ = [
    "QP_SOLVED",
    "QP_INFEASIBLE",
    "QP_NOT_PD",
    "QP_MAX_ITER",
    "QP_NONFINITE",
    "QP_SMALL_WORK",
    "QP_STATUS",
    "VIOLATION_TOL",
    "DEPENDENT_TOL",
    "INCONSISTENT_TOL",
    "qp_work_size",
    "qp_solve",
    "solve_dense_qp",
    "CBF_BOUND_NONE",
    "CBF_BOUND_NORM",
    "CBF_BOUND_COMPONENT",
    "CBF_BOUND_CODES",
    "CBF_OK",
    "CBF_INFEASIBLE",
    "CBF_UNSOLVED",
    "CBF_SMALL_WORK",
    "CBF_STATUS",
    "SLACK_PENALTY",
    "LIVE_TOL",
    "cbf_bound_code",
    "cbf_work_size",
    "cbf_workspace",
    "cbf_filter",
]

_JIT = {"cache": True, "error_model": "numpy"}  # no fastmath: results must not drift

_EPS = 2.220446049250313e-16

# Status codes of :func:`qp_solve`; QP_STATUS maps each to words.
QP_SOLVED = 0  #: the minimiser is in ``x``
QP_INFEASIBLE = 1  #: no ``x`` satisfies ``G x <= h`` (the dual step is unbounded)
QP_NOT_PD = 2  #: the Cholesky factorisation of ``H`` failed: ``H`` is not positive definite
QP_MAX_ITER = 3  #: the iteration cap was reached (numerical failure: cycling)
QP_NONFINITE = 4  #: an input or the result is not finite
QP_SMALL_WORK = 5  #: ``work`` or ``iwork`` is smaller than :func:`qp_work_size` says
QP_STATUS = (
    "solved",
    "infeasible: the constraints are inconsistent",
    "H is not positive definite",
    "iteration limit reached",
    "an input or the result is not finite",
    "the work arrays are smaller than qp_work_size",
)

#: Relative size of a violation taken for rounding (see the module notes), 64 ulp.
VIOLATION_TOL = 64 * _EPS
#: A row dependent on the active ones whose inconsistency ``δ`` (see :func:`qp_solve`) is at
#: most this relative to its terms is rounding, not an infeasible problem.
INCONSISTENT_TOL = 1e-9
#: A new normal with ``‖d₂‖² <= DEPENDENT_TOL ‖d‖²`` depends on the active ones (quadprog's
#: ``vsmall``, about 10 ulp, made relative).
DEPENDENT_TOL = 10 * _EPS


@njit(**_JIT)
def qp_work_size(nv, m):
    """Sizes ``(n_float, n_int)`` of the work arrays :func:`qp_solve` needs for ``nv``
    variables and ``m`` constraints: ``2 nv² + 4 nv + 1 + m`` floats, ``2 nv + m`` integers."""
    return 2 * nv * nv + 4 * nv + 1 + m, 2 * nv + m


@njit(**_JIT)
def _reflect(a, b):
    """Givens reflection ``[[c, s], [s, -c]]`` taking ``(a, b)`` to ``(ρ, 0)``."""
    rho = math.copysign(math.hypot(a, b), a)
    return a / rho, b / rho, rho


@njit(**_JIT)
def _drop(k, nact, Jt, R, u, active, flag):
    """Remove the ``k``-th active constraint: shift the later columns of ``R`` left and
    restore its triangle with reflections of rows ``(c, c+1)``, applied to the columns
    ``(c, c+1)`` of ``J`` too (so that ``Jᵀ N = [R; 0]`` still holds). The multipliers,
    the pending one at ``u[nact]`` included, shift down by one. Returns the new ``nact``."""
    nv = Jt.shape[0]
    flag[active[k]] = 0
    for i in range(flag.size):
        if flag[i] == 2:  # rows set aside as implied by the active set: look again
            flag[i] = 0
    for c in range(k, nact - 1):
        for i in range(c + 2):
            R[i, c] = R[i, c + 1]
        active[c] = active[c + 1]
    for c in range(k, nact):
        u[c] = u[c + 1]
    u[nact] = 0.0
    for c in range(k, nact - 1):
        b = R[c + 1, c]
        if b == 0.0:
            continue
        gc, gs, rho = _reflect(R[c, c], b)
        R[c, c] = rho
        R[c + 1, c] = 0.0
        for col in range(c + 1, nact - 1):
            p, q = R[c, col], R[c + 1, col]
            R[c, col] = gc * p + gs * q
            R[c + 1, col] = gs * p - gc * q
        for i in range(nv):
            p, q = Jt[c, i], Jt[c + 1, i]
            Jt[c, i] = gc * p + gs * q
            Jt[c + 1, i] = gs * p - gc * q
    return nact - 1


@njit(**_JIT)
def _add(p, nact, Jt, R, d, active, flag):
    """Make constraint ``p`` (with ``d = Jᵀn``) active: ``d[:nact]`` becomes the new
    column of ``R``, and reflections of the columns ``(j-1, j)`` of ``J``, ``j`` from the
    last down, fold ``d[nact:]`` into ``d[nact]``, the new diagonal of ``R``."""
    nv = Jt.shape[0]
    for i in range(nact):
        R[i, nact] = d[i]
    for j in range(nv - 1, nact, -1):
        if d[j] == 0.0:
            continue
        gc, gs, rho = _reflect(d[j - 1], d[j])
        d[j - 1] = rho
        d[j] = 0.0
        for i in range(nv):
            a, b = Jt[j - 1, i], Jt[j, i]
            Jt[j - 1, i] = gc * a + gs * b
            Jt[j, i] = gs * a - gc * b
    R[nact, nact] = d[nact]
    active[nact] = p
    flag[p] = 1
    return nact + 1


@njit(**_JIT)
def _fail(x, status):
    for i in range(x.size):
        x[i] = np.nan
    return status


@njit(**_JIT)
def _start(H, q, x, Jt, R, d):
    """``Jt = L⁻¹`` for ``H = L Lᵀ``, ``R = 0`` and the unconstrained minimum ``x = -H⁻¹q``;
    False if ``H`` is not positive definite. A diagonal ``H`` (both of the CBF filter's
    QPs) skips the ``O(nv³)`` factorisation."""
    nv = q.size
    diagonal = True
    for i in range(nv):
        for j in range(i):
            if H[i, j] != 0.0:
                diagonal = False
    if diagonal:
        for i in range(nv):
            if not H[i, i] > 0.0:  # also catches NaN
                return False
            for j in range(nv):
                Jt[i, j] = 0.0
                R[i, j] = 0.0
            Jt[i, i] = 1.0 / math.sqrt(H[i, i])
            x[i] = -(Jt[i, i] * (Jt[i, i] * q[i]))
        return True
    # Cholesky H = L Lᵀ (L in Jt's storage), then L⁻¹ (in R's): Jt = Jᵀ = L⁻¹.
    for j in range(nv):
        s = H[j, j]
        for k in range(j):
            s -= Jt[j, k] * Jt[j, k]
        if not s > 0.0:  # also catches NaN
            return False
        ljj = math.sqrt(s)
        Jt[j, j] = ljj
        for i in range(j + 1, nv):
            s = H[i, j]
            for k in range(j):
                s -= Jt[i, k] * Jt[j, k]
            Jt[i, j] = s / ljj
    for c in range(nv):
        for i in range(c):
            R[i, c] = 0.0
        R[c, c] = 1.0 / Jt[c, c]
        for i in range(c + 1, nv):
            s = 0.0
            for k in range(c, i):
                s -= Jt[i, k] * R[k, c]
            R[i, c] = s / Jt[i, i]
    for i in range(nv):
        for j in range(nv):
            Jt[i, j] = R[i, j] if j <= i else 0.0
    for i in range(nv):
        for j in range(nv):
            R[i, j] = 0.0

    # Unconstrained minimum x = -J Jᵀ q.
    for j in range(nv):
        s = 0.0
        for i in range(j + 1):
            s += Jt[j, i] * q[i]
        d[j] = s
    for i in range(nv):
        x[i] = 0.0
    for j in range(nv):
        for i in range(j + 1):
            x[i] -= Jt[j, i] * d[j]
    return True


@njit(**_JIT)
def qp_solve(H, q, G, h, x, work, iwork):
    """Solve ``min ½ xᵀHx + qᵀx`` subject to ``G x <= h`` exactly (Goldfarb-Idnani).

    Parameters
    ----------
    H : (nv, nv) float64
        Symmetric positive definite; only its lower triangle is read. Not modified.
    q : (nv,) float64
    G : (m, nv) float64
        Constraint rows (any layout); ``m`` may be 0. Not modified.
    h : (m,) float64
    x : (nv,) float64
        Output: the minimiser when the status is ``QP_SOLVED``; NaN otherwise.
    work : (n_float,) float64
        Scratch of at least ``qp_work_size(nv, m)[0]`` elements, C-contiguous.
    iwork : (n_int,) int64
        Scratch of at least ``qp_work_size(nv, m)[1]`` elements.

    Returns
    -------
    int
        ``QP_SOLVED``, ``QP_INFEASIBLE``, ``QP_NOT_PD``, ``QP_MAX_ITER``, ``QP_NONFINITE``
        or ``QP_SMALL_WORK`` (words in ``QP_STATUS``). A non-finite ``G`` or ``h`` is
        ``QP_NONFINITE``.

    Notes
    -----
    The method and its tolerances are in the module notes. Cost: ``O(nv³)`` to start,
    then per iteration ``O(m nv)`` for the slacks and ``O(nv²)`` for the steps.
    """
    nv = q.size
    m = h.size
    need_f, need_i = qp_work_size(nv, m)
    if work.size < need_f or iwork.size < need_i:
        return _fail(x, QP_SMALL_WORK)
    o = 0
    Jt = work[o : o + nv * nv].reshape((nv, nv))  # Jᵀ: row j is column j of J
    o += nv * nv
    R = work[o : o + nv * nv].reshape((nv, nv))
    o += nv * nv
    d = work[o : o + nv]
    o += nv
    z = work[o : o + nv]
    o += nv
    r = work[o : o + nv]
    o += nv
    u = work[o : o + nv + 1]
    o += nv + 1
    nrm = work[o : o + m]
    active = iwork[:nv]
    flag = iwork[nv : nv + m]
    cols = iwork[nv + m : 2 * nv + m]

    for i in range(m):
        s = 0.0
        for j in range(nv):
            s += G[i, j] * G[i, j]
        if not (math.isfinite(s) and math.isfinite(h[i])):
            return _fail(x, QP_NONFINITE)
        nrm[i] = math.sqrt(s)
        flag[i] = 0

    if not _start(H, q, x, Jt, R, d):
        return _fail(x, QP_NOT_PD)
    for i in range(nv + 1):
        u[i] = 0.0

    nact = 0
    max_iter = 10 * (m + nv) + 100
    it = 0
    while True:
        # Main iteration: pick the most violated constraint, by violation / ‖G_i‖.
        p = -1
        worst = 0.0
        sp = 0.0
        for i in range(m):
            if flag[i]:
                continue
            gx = 0.0
            for j in range(nv):
                gx += G[i, j] * x[j]
            s = h[i] - gx
            if not s < 0.0:
                continue
            mag = abs(h[i])
            for j in range(nv):
                mag += abs(G[i, j] * x[j])
            if not s < -VIOLATION_TOL * mag:
                continue
            if nrm[i] == 0.0:
                return _fail(x, QP_INFEASIBLE)  # 0 <= h_i < 0
            if s / nrm[i] < worst:
                worst = s / nrm[i]
                p = i
                sp = s
        if p < 0:
            break
        xinf = 0.0
        for j in range(nv):
            xinf = max(xinf, abs(x[j]))
        while True:  # steps towards constraint p (it stays chosen while others drop)
            it += 1
            if it > max_iter:
                return _fail(x, QP_MAX_ITER)
            dd = 0.0
            dd2 = 0.0
            nz = 0  # G's rows are sparse (the CBF filter's have at most 2 d + 1 entries)
            for i in range(nv):
                if G[p, i] != 0.0:
                    cols[nz] = i
                    nz += 1
            for j in range(nv):
                s = 0.0
                for a in range(nz):
                    s -= Jt[j, cols[a]] * G[p, cols[a]]
                d[j] = s
                dd += s * s
                if j >= nact:
                    dd2 += s * s
            for i in range(nv):
                z[i] = 0.0
            for j in range(nact, nv):
                for i in range(nv):
                    z[i] += Jt[j, i] * d[j]
            t1 = np.inf
            k1 = -1
            for k in range(nact - 1, -1, -1):
                s = d[k]
                for j in range(k + 1, nact):
                    s -= R[k, j] * r[j]
                r[k] = s / R[k, k]
            for k in range(nact):
                if r[k] > 0.0 and u[k] / r[k] < t1:
                    t1 = u[k] / r[k]
                    k1 = k
            if dd2 <= DEPENDENT_TOL * dd:
                # n lies in the span of the active normals: a step in dual space only.
                if k1 < 0:
                    # No multiplier can move: n_p = N r with r <= 0, so on the active
                    # constraints n_p·x = Σ r_k b_k, and row p fails by δ = -h_p + Σ r_k h_k
                    # whatever x is. Infeasible if δ is more than rounding; else row p
                    # holds while these constraints stay active.
                    delta = -h[p]
                    scale = abs(h[p]) + nrm[p] * xinf
                    for k in range(nact):
                        delta += r[k] * h[active[k]]
                        scale += abs(r[k] * h[active[k]])
                    if delta > INCONSISTENT_TOL * scale:
                        return _fail(x, QP_INFEASIBLE)
                    # Fold p's pending multiplier into the active ones (u_p n_p = Σ u_p r_k
                    # n_k keeps the dual stationarity); a negative one would break it.
                    for k in range(nact):
                        u[k] += u[nact] * r[k]
                        if u[k] < 0.0:
                            return _fail(x, QP_INFEASIBLE)
                    u[nact] = 0.0
                    flag[p] = 2
                    break
                for k in range(nact):
                    u[k] -= t1 * r[k]
                u[nact] += t1
                nact = _drop(k1, nact, Jt, R, u, active, flag)
                continue
            t2 = max(0.0, -sp / dd2)  # zᵀn = ‖d₂‖²; a rounding-satisfied p takes t = 0
            full = not (k1 >= 0 and t1 < t2)
            t = t2 if full else t1
            for i in range(nv):
                x[i] += t * z[i]
            for k in range(nact):
                u[k] -= t * r[k]
            u[nact] += t
            if full:
                nact = _add(p, nact, Jt, R, d, active, flag)
                break
            nact = _drop(k1, nact, Jt, R, u, active, flag)
            gx = 0.0
            for j in range(nv):
                gx += G[p, j] * x[j]
            sp = h[p] - gx
    for i in range(nv):
        if not math.isfinite(x[i]):
            return _fail(x, QP_NONFINITE)
    return QP_SOLVED


def solve_dense_qp(H, q, G, h) -> tuple[np.ndarray, int]:
    """:func:`qp_solve` on numpy arrays, with its workspace: returns ``(x, status)``.

    ``H`` ``(nv, nv)``, ``q`` ``(nv,)``, ``G`` ``(m, nv)``, ``h`` ``(m,)``, any float
    arrays; ``x`` is NaN unless the status is ``QP_SOLVED``.
    """
    H = np.ascontiguousarray(H, dtype=float)
    q = np.ascontiguousarray(q, dtype=float)
    G = np.ascontiguousarray(G, dtype=float).reshape(-1, q.size)
    h = np.ascontiguousarray(h, dtype=float).reshape(-1)
    nf, ni = qp_work_size(q.size, h.size)
    x = np.empty(q.size)
    status = qp_solve(H, q, G, h, x, np.empty(nf), np.empty(ni, dtype=np.int64))
    return x, int(status)


# -- the CBF safety filter ---------------------------------------------------------------

# Input-bound codes of :func:`cbf_filter` (``CBFFilter.u_max`` and ``mode``).
CBF_BOUND_NONE = 0  #: ``u_max`` is None
CBF_BOUND_NORM = 1  #: ``‖u_i‖ <= u_max``: the inscribed 16-gon in 2-D, box ``u_max/√d`` else
CBF_BOUND_COMPONENT = 2  #: ``|u_ik| <= u_max``
CBF_BOUND_CODES = {"norm": CBF_BOUND_NORM, "component": CBF_BOUND_COMPONENT}

# Status codes of :func:`cbf_filter`; CBF_STATUS maps each to words.
CBF_OK = 0  #: every condition holds for the returned input
CBF_INFEASIBLE = 1  #: some condition cannot hold: the least-violating input (CBFFilter.infeasible)
CBF_UNSOLVED = 2  #: infeasible, and the relaxed QP failed too: the nominal input, bounded
CBF_SMALL_WORK = 3  #: ``work`` or ``iwork`` is smaller than cbf_work_size; ``out`` untouched
CBF_STATUS = (
    "ok",
    "infeasible: the least-violating input",
    "unsolved: the relaxed QP failed, the nominal input within the bounds",
    "the work arrays are smaller than cbf_work_size",
)

#: ``CBFFilter.SLACK_PENALTY``: the weight of the squared slacks of the relaxed QP.
SLACK_PENALTY = 1e6
#: A CBF row is live when its norm exceeds this times ``max(1, max |x|)`` (CBFFilter).
LIVE_TOL = 1e-12


def cbf_bound_code(u_max, mode) -> int:
    """``CBF_BOUND_*`` for ``CBFFilter``'s ``u_max`` (None or float) and ``mode``."""
    if u_max is None:
        return CBF_BOUND_NONE
    return CBF_BOUND_COMPONENT if mode == "component" else CBF_BOUND_NORM


@njit(**_JIT)
def _n_faces(d, bound):
    if bound == CBF_BOUND_NONE:
        return 0
    return 16 if (d == 2 and bound == CBF_BOUND_NORM) else 2 * d


@njit(**_JIT)
def cbf_work_size(n, d, n_obs, pairs, bound):
    """Sizes ``(n_float, n_int)`` of the work arrays :func:`cbf_filter` needs.

    ``n`` agents in ``d`` dimensions, ``n_obs`` obstacles, ``pairs`` whether ``d_min > 0``,
    ``bound`` a ``CBF_BOUND_*`` code. With ``nv = n d`` inputs, ``nr = n n_obs (+ n(n-1)/2)``
    CBF rows and ``nb = 16 n`` (2-D norm bound) or ``2 d n`` bound rows, the relaxed QP,
    the largest, has ``nv + nr`` variables and ``nr + nb`` rows: about
    ``3 (nv + nr)² + (nr + nb)(nv + nr) + nr nv`` floats (n = 16, d = 2, 2 obstacles:
    1.4 MB).
    """
    nv = n * d
    nr = n * n_obs + (n * (n - 1) // 2 if pairs else 0)
    f = _n_faces(d, bound)
    nb = n * f
    nv2 = nv + nr
    mq = nr + nb
    qf, qi = qp_work_size(nv2, mq)
    own = nr * nv + 2 * nr + f * d + nv
    block = nv2 * nv2 + nv2 + mq * nv2 + mq + nv2 + qf
    return own + block, nr + qi


def cbf_workspace(n, d, n_obs, d_min, u_max, mode) -> tuple[np.ndarray, np.ndarray]:
    """Work arrays ``(work, iwork)`` for :func:`cbf_filter` with these sizes and options
    (``CBFFilter``'s ``d_min``, ``u_max``, ``mode``)."""
    nf, ni = cbf_work_size(n, d, n_obs, d_min > 0, cbf_bound_code(u_max, mode))
    return np.zeros(nf), np.zeros(ni, dtype=np.int64)


@njit(**_JIT)
def cbf_filter(
    x, v, u_nom, centers, cvel, radius, margin, d_min, k0, k1, u_max, bound, out, work, iwork
):
    """The CBF safety filter for one state: the compiled twin of ``CBFFilter._filter``.

    The exponential CBF conditions ``ḧ + k1 ḣ + k0 h >= 0`` (Nguyen & Sreenath 2016) of
    the barriers ``h_ik = ‖x_i − O_k‖² − (r_k + margin)²`` and, if ``d_min > 0``,
    ``h_ij = ‖x_i − x_j‖² − d_min²`` (``i < j``) are the rows ``G u <= h`` of
    ``CBFFilter.constraints`` (agent-major obstacle rows, then pairs). ``out`` receives:

    1. ``u_nom`` itself if every row and the bound polytope hold for it;
    2. else, with each row scaled to a unit gradient and the rows of norm at most
       ``LIVE_TOL max(1, max |x|)`` left out (a failing one makes the call infeasible),
       the projection onto the one half-space if one row is left and there is no bound;
    3. else the QP ``min ½‖u − u_nom‖²`` under the rows and the bound polytope
       (:func:`qp_solve`);
    4. if that QP is infeasible (or fails), the least-violating input: the unit rows
       softened by slacks ``s`` penalised ``SLACK_PENALTY ‖s‖²``, the bounds hard; should
       that QP fail too, ``u_nom``;

    and in cases 3-4 each agent's input is finally scaled into its bound polytope
    (``CBFFilter.within_bounds``).

    Parameters
    ----------
    x, v : (n, d) float64
        Positions (m) and velocities (m/s).
    u_nom : (n, d) float64
        The nominal input (m/s²).
    centers : (n_obs, d) float64
        Obstacle centres (m); ``n_obs`` may be 0.
    cvel : (n_obs, d) float64
        The centres' velocities (m/s; docs/equations.md §11.7): an obstacle row reads the
        relative velocity ``v_i - dO_k/dt`` (``d²O_k/dt² = 0``: piecewise-linear motion),
        so ``ḣ = 2 (x_i - O_k)·(v_i - dO_k/dt)``; zeros for still obstacles.
    radius : (n_obs,) float64
        Obstacle radii (m).
    margin, d_min, k0, k1 : float
        ``CBFFilter``'s clearance (m), pair distance (m; 0: no pair rows) and ECBF gains.
    u_max : float
        The input bound (m/s²); ignored when ``bound`` is ``CBF_BOUND_NONE``.
    bound : int
        ``CBF_BOUND_NONE``, ``CBF_BOUND_NORM`` (the inscribed 16-gon in 2-D, the box
        ``|u_ik| <= u_max/√d`` else) or ``CBF_BOUND_COMPONENT`` (``|u_ik| <= u_max``);
        :func:`cbf_bound_code` maps ``CBFFilter``'s ``u_max, mode``.
    out : (n, d) float64
        Output: the filtered input (m/s²). May not alias ``u_nom``.
    work, iwork : float64, int64 (1-D, C-contiguous)
        Scratch of at least ``cbf_work_size(n, d, n_obs, d_min > 0, bound)`` elements.

    Returns
    -------
    int
        ``CBF_OK``, ``CBF_INFEASIBLE``, ``CBF_UNSOLVED`` or ``CBF_SMALL_WORK`` (words in
        ``CBF_STATUS``). A caller counts ``CBFFilter.infeasible`` as ``status != CBF_OK`` and
        ``CBFFilter.unsolved`` as ``status == CBF_UNSOLVED``.
    """
    n, dd = x.shape
    n_obs = centers.shape[0]
    nv = n * dd
    pairs = d_min > 0
    nr = n * n_obs + (n * (n - 1) // 2 if pairs else 0)
    f = _n_faces(dd, bound)
    nb = n * f
    need_f, need_i = cbf_work_size(n, dd, n_obs, pairs, bound)
    if work.size < need_f or iwork.size < need_i:
        return CBF_SMALL_WORK
    o = 0
    gc = work[o : o + nr * nv].reshape((nr, nv))
    o += nr * nv
    hc = work[o : o + nr]
    o += nr
    nrm = work[o : o + nr]
    o += nr
    faces = work[o : o + f * dd].reshape((f, dd))
    o += f * dd
    sol = work[o : o + nv]
    o += nv
    rest = work[o:]
    live = iwork[:nr]
    iqp = iwork[nr:]

    # The rows of CBFFilter.constraints.
    for r in range(nr):
        for c in range(nv):
            gc[r, c] = 0.0
    row = 0
    for i in range(n):
        for k in range(n_obs):
            hb = 0.0
            hdot = 0.0
            vv = 0.0
            for c in range(dd):
                rel = x[i, c] - centers[k, c]
                w = v[i, c] - cvel[k, c]
                hb += rel * rel
                hdot += rel * w
                vv += w * w
                gc[row, i * dd + c] = -2.0 * rel
            rk = radius[k] + margin
            hc[row] = 2.0 * vv + k1 * (2.0 * hdot) + k0 * (hb - rk * rk)
            row += 1
    if pairs:
        for i in range(n):
            for j in range(i + 1, n):
                dxdx = 0.0
                dxdv = 0.0
                dvdv = 0.0
                for c in range(dd):
                    dx = x[i, c] - x[j, c]
                    dv = v[i, c] - v[j, c]
                    dxdx += dx * dx
                    dxdv += dx * dv
                    dvdv += dv * dv
                    gc[row, i * dd + c] = -2.0 * dx
                    gc[row, j * dd + c] = 2.0 * dx
                hc[row] = 2.0 * dvdv + k1 * 2.0 * dxdv + k0 * (dxdx - d_min * d_min)
                row += 1

    # One agent's bound polytope (CBFFilter._faces).
    limit = 0.0
    polygon = dd == 2 and bound == CBF_BOUND_NORM
    if polygon:
        for a in range(16):
            ang = 2.0 * np.pi * a / 16.0
            faces[a, 0] = math.cos(ang)
            faces[a, 1] = math.sin(ang)
        limit = u_max * math.cos(np.pi / 16.0)  # inscribed: vertices on the circle
    elif f > 0:
        for a in range(f):
            for c in range(dd):
                faces[a, c] = 0.0
        for c in range(dd):
            faces[c, c] = 1.0
            faces[dd + c, c] = -1.0
        limit = u_max / math.sqrt(dd) if bound == CBF_BOUND_NORM else u_max

    # The shortcut: u_nom itself when it satisfies every row.
    holds = True
    for r in range(nr):
        s = 0.0
        for c in range(nv):
            s += gc[r, c] * u_nom.flat[c]
        if not s <= hc[r]:
            holds = False
            break
    if holds:
        for i in range(n):
            for a in range(f):
                s = 0.0
                for c in range(dd):
                    s += faces[a, c] * u_nom[i, c]
                if not s <= limit:
                    holds = False
        if holds:
            for i in range(n):
                for c in range(dd):
                    out[i, c] = u_nom[i, c]
            return CBF_OK

    # Unit gradients, and the live rows (a row no input moves holds or fails whatever u is).
    xmax = 1.0
    for i in range(n):
        for c in range(dd):
            xmax = max(xmax, abs(x[i, c]))
    stuck = False
    nl = 0
    for r in range(nr):
        s = 0.0
        for c in range(nv):
            s += gc[r, c] * gc[r, c]
        nrm[r] = math.sqrt(s)
        if nrm[r] > LIVE_TOL * xmax:
            live[nl] = r
            nl += 1
        elif hc[r] < 0.0:
            stuck = True

    if nl == 1 and nb == 0:  # one half-space: the projection is the closed-form answer
        r = live[0]
        s = 0.0
        for c in range(nv):
            s += gc[r, c] / nrm[r] * u_nom.flat[c]
        excess = max(0.0, s - hc[r] / nrm[r])
        for i in range(n):
            for c in range(dd):
                out[i, c] = u_nom[i, c] - excess * (gc[r, i * dd + c] / nrm[r])
        return CBF_INFEASIBLE if stuck else CBF_OK

    for c in range(nv):
        sol[c] = u_nom.flat[c]
    unsolved = False
    mq = nl + nb
    if mq:
        status = _cbf_qp(gc, hc, nrm, live, nl, faces, limit, n, u_nom, 0, rest, iqp, sol)
        if status != QP_SOLVED:
            stuck = True
            status = _cbf_qp(gc, hc, nrm, live, nl, faces, limit, n, u_nom, nl, rest, iqp, sol)
            if status != QP_SOLVED:
                unsolved = True  # the last resort: u_nom, within the bounds below
                for c in range(nv):
                    sol[c] = u_nom.flat[c]

    # CBFFilter.within_bounds
    for i in range(n):
        scale = 1.0
        if polygon:
            reach = -np.inf
            for a in range(16):
                reach = max(reach, faces[a, 0] * sol[i * dd] + faces[a, 1] * sol[i * dd + 1])
            scale = min(1.0, limit / max(reach, 2.2250738585072014e-308))
            if math.isnan(sol[i * dd]) or math.isnan(sol[i * dd + 1]):
                scale = np.nan  # as numpy's max and minimum: a NaN input stays NaN
        for c in range(dd):
            w = sol[i * dd + c]
            if f > 0 and not polygon:  # np.clip, NaN kept
                if w > limit:
                    w = limit
                elif w < -limit:
                    w = -limit
            out[i, c] = w * scale
    if unsolved:
        return CBF_UNSOLVED
    return CBF_INFEASIBLE if stuck else CBF_OK


@njit(**_JIT)
def _cbf_qp(gc, hc, nrm, live, nl, faces, limit, n, u_nom, n_slack, work, iwork, sol):
    """The filter's QP into ``sol`` ``(n d,)``; returns :func:`qp_solve`'s status.

    ``n_slack = 0``: ``min ½‖u − u_nom‖²`` under the unit live rows and the bound rows.
    ``n_slack = nl``: the relaxed QP over ``(u, s)``, ``min ½‖u − u_nom‖² + ½ SLACK_PENALTY
    ‖s‖²`` under ``G u − s <= h`` and the bound rows (``CBFFilter._relaxed``).
    """
    f, dd = faces.shape
    nv = n * dd
    nq = nv + n_slack
    mq = nl + n * f
    o = 0
    H = work[o : o + nq * nq].reshape((nq, nq))
    o += nq * nq
    qq = work[o : o + nq]
    o += nq
    G = work[o : o + mq * nq].reshape((mq, nq))
    o += mq * nq
    h = work[o : o + mq]
    o += mq
    xq = work[o : o + nq]
    o += nq
    for i in range(nq):
        for j in range(nq):
            H[i, j] = 0.0
        H[i, i] = 1.0 if i < nv else SLACK_PENALTY
        qq[i] = -u_nom.flat[i] if i < nv else 0.0
    for a in range(mq):
        for j in range(nq):
            G[a, j] = 0.0
    for a in range(nl):
        r = live[a]
        for c in range(nv):
            G[a, c] = gc[r, c] / nrm[r]
        h[a] = hc[r] / nrm[r]
        if n_slack:
            G[a, nv + a] = -1.0
    for i in range(n):
        for b in range(f):
            a = nl + i * f + b
            for c in range(dd):
                G[a, i * dd + c] = faces[b, c]
            h[a] = limit
    status = qp_solve(H, qq, G, h, xq, work[o:], iwork)
    if status == QP_SOLVED:
        for c in range(nv):
            sol[c] = xq[c]
    return status


# Every cached kernel above is keyed on all the compiled sources (backends._cache).
stamp(globals())

"""Sparse interactions for large swarms: the paper protocol with ``formation_pairs = "graph"``.

With ``pairs = "graph"`` the formation law of eq. (10) sums over the agents that agent ``i``
receives from (weights ``a_ij``), exactly like the velocity law (eq. 11). On a sparse graph
(about ``k = 6`` neighbours per agent) and with obstacles culled by their detection radius,
one right-hand side costs ``O(N k)`` time and memory instead of ``O(N^2)``:

    u_i = - Σ_{j: a_ij > 0} a_ij 2a φ'(s_ij, h_ij) (x_i - x_j)           (eqs. 9-10, pairs="graph")
          - Σ_{j: a_ij > 0} a_ij β e_ij / (1 + ||e_ij||^2)                (eqs. 11-12)
          - Σ_{k: δ_ik <= R_k} 2 ∂U_k/∂(δ^2) (x_i - O_k)                  (eqs. 13-15)

with ``s_ij = ||x_i - x_j||^2``, ``e_ij = v_i - v_j`` and ``δ_ik = ||x_i - O_k||``. This is
term for term :class:`formsim.protocols.paper.FormationTerm` (``w_ij = a_ij``),
:class:`~formsim.protocols.paper.VelocityConsensusTerm` and
:class:`~formsim.protocols.paper.ObstacleAvoidanceTerm`: the obstacle gradient is the same
rational expression, zero beyond ``R_k`` and continued inside ``r_k`` (a trial stage stays
finite; an accepted state with ``δ <= r`` ends the run as a collision).

Data layout
-----------
* The state is flat, ``y = [x.ravel(), v.ravel()]`` with ``x, v`` of shape ``(n, d)``, as in
  :class:`formsim.dynamics.ClosedLoop`; ``d = 2`` and ``d = 3`` (any ``d >= 1``) share one
  code path.
* The graph is CSR: row ``i`` (``indices[indptr[i]:indptr[i+1]]``, sorted) lists the agents
  ``j`` with ``a_ij > 0``, with ``weights`` (``a_ij``) and ``distances`` (``h_ij``) alongside.
* Obstacles sit in a static cell list built once: a uniform grid of cell size ``>= max R``
  over the bounding box of the detection balls. Each obstacle is listed in every cell its
  (slightly padded) detection ball touches, so an agent reads only its own cell. Agents
  outside the grid see no obstacle. If the grid would have too many cells (obstacles far
  apart), the cell size grows; the lists only get longer, never incomplete.

Nothing of size ``n x n`` is ever formed. The kernels are numba-compiled (``cache=True``,
``error_model="numpy"``, no ``fastmath``) and run over agents with ``prange`` from
:data:`PARALLEL_MIN_AGENTS` agents (threads cost more than they give below that).

Each law is one scalar ``@njit`` function called by the pair loops: the formation kernel's
``∂φ/∂s`` (:func:`_kernel_ds`), the velocity adjust gain (:func:`_velocity_gain`) and the
obstacle gradient of eq. (14) (:func:`_obstacle_ds2`). Kernel codes come from
``KERNEL_CODES`` (:mod:`formsim.model.potentials`), the RK4 weights from
:class:`formsim.integrate.rk.RK4`, the fixed-step grid from
:func:`~formsim.integrate.rk.fixed_step_end`, and messages from
:class:`formsim.integrate.outcomes.Outcome`.

numba's cache
-------------
Every kernel is cached (``cache=True``) and keyed, by
:func:`formsim.backends._cache.stamp` at the end of this module, on a hash of all the
compiled sources (``backends/``, ``integrate/``, ``model/potentials.py``), not only this
file: an edit to any of them recompiles the kernels. The scalar laws are still spelled
here (the kernel codes tested in :func:`_kernel_ds` are pinned to ``KERNEL_CODES`` by
``tests/test_backend_sparse.py``).

Departures from :func:`formsim.simulate`
-----------------------------------------
* Only fixed-step RK4. Collisions are checked at step ends (``δ <= r`` for some agent and
  obstacle) and reported at the step end; they are not located by root finding. A step
  whose end state is non-finite ends the run as ``"diverged"``.
* There is no agent-agent collision event (``collision_distance``) and no reference,
  saturation or CBF term; :meth:`SparseSwarm.from_scenario` refuses scenarios with them.
"""

from __future__ import annotations

import math
import numbers
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..checks import integer, real_array, real_scalar
from ..errors import FormsimError
from ..integrate.outcomes import Outcome
from ..integrate.rk import RK4, fixed_step_count, fixed_step_end
from ..model.obstacles import Obstacle, ObstacleField
from ..model.potentials import KERNEL_CODES, KERNELS, Kernel
from ..results import EventInfo
from ._cache import stamp

__all__ = [
    "SparseSwarm",
    "Stepper",
    "SparseResult",
    "rhs",
    "rk4_step",
    "simulate_sparse",
    "KERNEL_CODES",
    "PARALLEL_MIN_AGENTS",
]

_JIT = {"cache": True, "error_model": "numpy"}  # no fastmath: results must not drift

# KERNEL_CODES (imported above, from formsim.model.potentials) maps kernel names to the
# integer codes the compiled right-hand side branches on.
#: From this many agents the right-hand side runs on threads (``numba.prange``).
PARALLEL_MIN_AGENTS = 2000
_MAX_CELLS_ABS = 1 << 24  # cap on grid cells, whatever the obstacle count


# ----------------------------------------------------------------------------------
# the laws, one scalar function each (numpy twins in formsim.model.potentials)
# ----------------------------------------------------------------------------------
# The association of each product is this path's
# own (it differs from dense.py's), kept so that results do not change.


@njit(**_JIT)
def _kernel_ds(kernel, s, h):
    """``∂φ/∂s (s, h)`` of the kernel with code ``kernel`` (``KERNEL_CODES``), eqs. (9)-(10).

    Code 0, log-inverse-square: ``(s - h^2) / s^2``; code 1, log-inverse:
    ``(1 - h / sqrt(s)) / (2 s)``. ``s``: squared distance (m^2); ``h``: desired distance (m).
    """
    if kernel == 0:
        return (s - h * h) / (s * s)
    return (1.0 - h / math.sqrt(s)) / (2.0 * s)


@njit(**_JIT)
def _velocity_gain(beta_w, ee):
    """``a_ij Ψ(e) = (β a_ij / (1 + ||e||^2)) e`` (eq. 12): the factor of ``e``, with
    ``beta_w = β a_ij`` and ``ee = ||e||^2``."""
    return beta_w / (1.0 + ee)


@njit(**_JIT)
def _obstacle_ds2(gamma, r2, big_r2, q):
    """``2 ∂U/∂(δ^2) = -4γ (R^2 - r^2)(R^2 - δ^2) / (δ^2 - r^2)^3`` at ``q = δ^2`` (eq. 14).

    Times ``(x_i - O)`` it is the gradient of eq. (14); callers apply it for ``q <= R^2``.
    """
    t = q - r2
    return (-4.0 * gamma) * (big_r2 - r2) * (big_r2 - q) / (t * t * t)


# ----------------------------------------------------------------------------------
# compiled kernels
# ----------------------------------------------------------------------------------


@njit(inline="always", **_JIT)
def _cell_of(y, base, d, lo, inv_cs, shape):
    """Linear (row-major) grid cell of the point ``y[base:base+d]``, or -1 outside the grid."""
    cell = 0
    for c in range(d):
        t = (y[base + c] - lo[c]) * inv_cs
        # ``not (0 <= t < shape)`` is also true for NaN: a non-finite agent sees no obstacle.
        if not (t >= 0.0 and t < shape[c]):
            return -1
        cell = cell * shape[c] + int(t)
    return cell


def _make_kernels(parallel: bool):
    """The right-hand side and the RK4 vector updates, threaded (``prange``) or not.

    One source for both: with ``parallel=False`` numba runs ``prange`` as ``range``. Each
    kernel reads the closure variable ``cache_key``: numba's cache keys a closure by its
    free variables' values, so the two builds do not overwrite each other in the cache.
    """
    jit = njit(parallel=parallel, **_JIT)
    cache_key = int(parallel)
    # The RK4 weights as closure variables: numba keys its cache on their values too, so an
    # edit to the tableau in integrate/rk.py is seen (a global read would be frozen).
    b1, b2, b3, b4 = (float(b) for b in RK4.B)

    @jit
    def rhs_kernel(y, out, n, dtag, g, a2, beta, kernel, gamma, inv_cs):
        """``out = dy/dt`` at ``y``; ``d = len(dtag)`` is a compile-time constant.

        Per agent the coordinates live in three scalar slots (unused ones stay 0 and every
        load of them is guarded by ``d``), so ``d = 1, 2, 3`` share this code and the sums
        stay in registers. The body is written out in the loop on purpose: passing the
        arrays to a helper per agent costs reference counts (atomics) per agent, and
        accumulating into ``out`` makes LLVM reload it after every store (it cannot rule
        out that ``out`` aliases ``y``); each was several times slower.
        """
        cache_key  # noqa: B018 - the closure variable that keys the cache (see above)
        d = len(dtag)
        indptr, indices, w, h, centers, r2, big_r2, lo, shape, cstart, citems = g
        nd = n * d
        for i in prange(n):
            bx = i * d
            bv = nd + bx
            x0 = y[bx]
            v0 = y[bv]
            x1 = y[bx + 1] if d > 1 else 0.0
            v1 = y[bv + 1] if d > 1 else 0.0
            x2 = y[bx + 2] if d > 2 else 0.0
            v2 = y[bv + 2] if d > 2 else 0.0
            u0 = 0.0
            u1 = 0.0
            u2 = 0.0
            for p in range(indptr[i], indptr[i + 1]):
                jx = indices[p] * d
                jv = nd + jx
                dx0 = x0 - y[jx]
                dv0 = v0 - y[jv]
                dx1 = x1 - y[jx + 1] if d > 1 else 0.0
                dv1 = v1 - y[jv + 1] if d > 1 else 0.0
                dx2 = x2 - y[jx + 2] if d > 2 else 0.0
                dv2 = v2 - y[jv + 2] if d > 2 else 0.0
                s = dx0 * dx0 + dx1 * dx1 + dx2 * dx2
                e2 = dv0 * dv0 + dv1 * dv1 + dv2 * dv2
                cf = (a2 * w[p]) * _kernel_ds(kernel, s, h[p])
                cv = _velocity_gain(beta * w[p], e2)
                u0 -= cf * dx0 + cv * dv0
                u1 -= cf * dx1 + cv * dv1
                u2 -= cf * dx2 + cv * dv2
            cell = _cell_of(y, bx, d, lo, inv_cs, shape)
            if cell >= 0:
                for q in range(cstart[cell], cstart[cell + 1]):
                    k = citems[q]
                    o0 = x0 - centers[k, 0]
                    o1 = x1 - centers[k, 1] if d > 1 else 0.0
                    o2 = x2 - centers[k, 2] if d > 2 else 0.0
                    qq = o0 * o0 + o1 * o1 + o2 * o2
                    if qq <= big_r2[k]:
                        cf = _obstacle_ds2(gamma, r2[k], big_r2[k], qq)
                        u0 -= cf * o0
                        u1 -= cf * o1
                        u2 -= cf * o2
            out[bx] = v0
            out[bv] = u0
            if d > 1:
                out[bx + 1] = v1
                out[bv + 1] = u1
            if d > 2:
                out[bx + 2] = v2
                out[bv + 2] = u2

    @jit
    def axpy(out, y, c, k):
        """``out = y + c k``."""
        cache_key  # noqa: B018
        for i in prange(y.size):
            out[i] = y[i] + c * k[i]

    @jit
    def combine(out, y, h, k1, k2, k3, k4):
        """``out = y + h (b1 k1 + b2 k2 + b3 k3 + b4 k4)``, ``b = RK4.B``; ``out`` may be ``y``."""
        cache_key  # noqa: B018
        for i in prange(y.size):
            out[i] = y[i] + h * (((b1 * k1[i] + b2 * k2[i]) + b3 * k3[i]) + b4 * k4[i])

    return rhs_kernel, axpy, combine


_SERIAL = _make_kernels(False)
_PARALLEL = _make_kernels(True)


@njit(**_JIT)
def _check_state(y, n, d, g, inv_cs):
    """``(code, agent, obstacle, clearance)``: 0 fine, 1 non-finite, 2 inside an obstacle.

    A non-finite agent wins (the first one); else the agent-obstacle pair of least
    clearance ``δ - r <= 0``.
    """
    indptr, indices, w, h, centers, r2, big_r2, lo, shape, cstart, citems = g
    nd = n * d
    best_i = -1
    best_k = -1
    best = 0.0
    for i in range(n):
        bx = i * d
        for c in range(d):
            if not (math.isfinite(y[bx + c]) and math.isfinite(y[nd + bx + c])):
                return 1, i, -1, math.nan
        cell = _cell_of(y, bx, d, lo, inv_cs, shape)
        if cell >= 0:
            for q in range(cstart[cell], cstart[cell + 1]):
                k = citems[q]
                qq = 0.0
                for c in range(d):
                    dx = y[bx + c] - centers[k, c]
                    qq += dx * dx
                if qq <= r2[k]:
                    clear = math.sqrt(qq) - math.sqrt(r2[k])
                    if best_i < 0 or clear < best:
                        best_i, best_k, best = i, k, clear
    if best_i >= 0:
        return 2, best_i, best_k, best
    return 0, -1, -1, 0.0


@njit(**_JIT)
def _cells_of_points(x, lo, inv_cs, shape):
    n, d = x.shape
    flat = x.ravel()
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = _cell_of(flat, i * d, d, lo, inv_cs, shape)
    return out


# ----------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------


def _int_array(field_name: str, value, ndim: int = 1) -> np.ndarray:
    if isinstance(value, str | bytes):
        raise FormsimError(field_name, f"expected integers, got the string {value!r}")
    arr = np.asarray(value)
    if arr.size == 0:
        arr = arr.astype(np.int64)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise FormsimError(field_name, f"must hold integers, got dtype {arr.dtype}")
    if arr.ndim != ndim:
        raise FormsimError(field_name, f"must be {ndim}-D, got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def _kernel_code(kernel) -> int:
    if isinstance(kernel, Kernel):
        kernel = getattr(kernel, "name", None) if type(kernel) in KERNELS.values() else None
        if kernel is None:
            raise FormsimError(
                "kernel", f"the sparse path compiles only the named kernels {sorted(KERNELS)}"
            )
    if isinstance(kernel, str) and kernel in KERNEL_CODES:
        return KERNEL_CODES[kernel]
    if isinstance(kernel, numbers.Integral) and not isinstance(kernel, bool):
        if int(kernel) in KERNEL_CODES.values():
            return int(kernel)
    codes = ", ".join(str(c) for c in sorted(KERNEL_CODES.values()))
    raise FormsimError(
        "kernel", f"unknown kernel {kernel!r}; choose one of {sorted(KERNEL_CODES)} (or {codes})"
    )


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr)
    arr.setflags(write=False)
    return arr


def _obstacle_arrays(obstacles, dim: int):
    """``(centers, radius, detection_radius)`` from Obstacles, an ObstacleField or 3 arrays."""
    if isinstance(obstacles, ObstacleField):
        return obstacles.centers, obstacles.radius, obstacles.detection_radius
    obstacles = tuple(obstacles)
    if len(obstacles) == 0:
        return np.zeros((0, dim)), np.zeros(0), np.zeros(0)
    if all(isinstance(o, Obstacle) for o in obstacles):
        f = ObstacleField(obstacles, dim)
        return f.centers, f.radius, f.detection_radius
    if len(obstacles) == 3 and not any(isinstance(o, Obstacle) for o in obstacles):
        return obstacles
    raise FormsimError(
        "obstacles",
        "give a sequence of formsim.Obstacle, an ObstacleField, or the three arrays "
        "(centers (m, d), radius (m,), detection_radius (m,))",
    )


def _build_cells(centers: np.ndarray, big_r: np.ndarray, d: int):
    """Static cell list: ``(lo, cell_size, shape, cell_start, cell_items)``."""
    m = centers.shape[0]
    if m == 0:
        return np.zeros(d), 1.0, np.zeros(d, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64)
    box_lo = (centers - big_r[:, None]).min(axis=0)
    box_hi = (centers + big_r[:, None]).max(axis=0)
    scale = float(max(np.abs(box_lo).max(), np.abs(box_hi).max(), big_r.max()))
    # Padding absorbs the rounding of (x - lo) / cs against the exact cell boxes.
    pad = 1e-9 * scale
    lo = box_lo - 2 * pad
    extent = (box_hi + 2 * pad) - lo
    cs = float(big_r.max())
    cap = min(max(4096, 64 * m), _MAX_CELLS_ABS)
    while True:
        shape = np.maximum(1, np.ceil(extent / cs)).astype(np.int64)
        if float(np.prod(shape.astype(float))) <= cap:
            break
        cs *= 1.25
    # Per obstacle: the index range of cells its padded detection box overlaps.
    reach = big_r + pad
    i_lo = np.clip(np.floor((centers - reach[:, None] - lo) / cs), 0, shape - 1).astype(np.int64)
    i_hi = np.clip(np.floor((centers + reach[:, None] - lo) / cs), 0, shape - 1).astype(np.int64)
    span = int((i_hi - i_lo).max()) + 1
    offs = np.stack(np.meshgrid(*([np.arange(span)] * d), indexing="ij"), -1).reshape(-1, d)
    idx = i_lo[:, None, :] + offs[None, :, :]  # (m, span^d, d)
    ok = (idx <= i_hi[:, None, :]).all(-1)
    # Keep only cells whose box lies within R (+pad) of the centre.
    cell_lo = lo + idx * cs
    gap = np.maximum(
        0.0, np.maximum(cell_lo - centers[:, None, :], centers[:, None, :] - (cell_lo + cs))
    )
    ok &= (gap * gap).sum(-1) <= (reach * (1 + 1e-12))[:, None] ** 2
    lin = np.zeros(idx.shape[:2], dtype=np.int64)
    for c in range(d):
        lin = lin * shape[c] + idx[..., c]
    ob = np.broadcast_to(np.arange(m)[:, None], lin.shape)
    lin, ob = lin[ok], ob[ok]
    order = np.lexsort((ob, lin))
    lin, ob = lin[order], ob[order]
    ncell = int(np.prod(shape))
    start = np.zeros(ncell + 1, dtype=np.int64)
    np.cumsum(np.bincount(lin, minlength=ncell), out=start[1:])
    return lo, cs, shape, start, np.ascontiguousarray(ob, dtype=np.int64)


# ----------------------------------------------------------------------------------
# the swarm
# ----------------------------------------------------------------------------------


class SparseSwarm:
    """A large swarm under the paper protocol with ``pairs = "graph"``, stored sparsely.

    Parameters
    ----------
    indptr : array_like of int, shape (n + 1,)
    indices : array_like of int, shape (nnz,)
        CSR neighbour lists: row ``i`` is ``indices[indptr[i]:indptr[i + 1]]``, the agents
        ``j`` that agent ``i`` receives from (``a_ij > 0``). No self-loops, no repeats; rows
        are sorted on construction.
    weights : array_like, shape (nnz,)
        ``a_ij > 0``.
    distances : array_like, shape (nnz,)
        ``h_ij > 0``; where both ``i -> j`` and ``j -> i`` are edges they must agree.
    dim : int
        Space dimension ``d``.
    a, beta, gamma : float
        Formation, velocity and avoidance coefficients (``>= 0``).
    kernel : str or int
        ``"log-inverse-square"`` (0, default) or ``"log-inverse"`` (1).
    centers, radius, detection_radius : array_like, optional
        Obstacles: ``(m, d)``, ``(m,)`` with ``r > 0``, ``(m,)`` with ``R > r``.

    Raises
    ------
    FormsimError
        Naming the offending field.

    Notes
    -----
    Arrays are stored read-only; ``nbytes`` is the memory they hold.
    """

    __slots__ = (
        "n",
        "dim",
        "indptr",
        "indices",
        "weights",
        "distances",
        "a",
        "beta",
        "gamma",
        "kernel",
        "centers",
        "radius",
        "detection_radius",
        "cell_lo",
        "cell_size",
        "cell_shape",
        "cell_start",
        "cell_items",
        "_g",
        "_steppers",
    )

    def __init__(
        self,
        indptr,
        indices,
        weights,
        distances,
        *,
        dim: int,
        a: float,
        beta: float,
        gamma: float,
        kernel="log-inverse-square",
        centers=None,
        radius=None,
        detection_radius=None,
    ):
        d = integer("dim", dim, minimum=1)
        if d > 3:
            raise FormsimError("dim", f"({d}) the sparse path supports d = 1, 2 or 3")
        ptr = _int_array("indptr", indptr)
        if ptr.size < 2:
            raise FormsimError("indptr", f"needs n + 1 >= 2 entries, got {ptr.size}")
        n = ptr.size - 1
        idx = _int_array("indices", indices)
        nnz = idx.size
        if ptr[0] != 0 or ptr[-1] != nnz:
            raise FormsimError(
                "indptr",
                f"must start at 0 and end at len(indices) = {nnz}; got {ptr[0]} and {ptr[-1]}",
            )
        steps = np.diff(ptr)
        if (steps < 0).any():
            i = int(np.argmax(steps < 0))
            raise FormsimError("indptr", f"must be non-decreasing; entry {i + 1} < entry {i}")
        w = real_array("weights", weights, ndim=1)
        h = real_array("distances", distances, ndim=1)
        for name, arr in (("weights", w), ("distances", h)):
            if arr.size != nnz:
                raise FormsimError(name, f"needs {nnz} entries (one per edge), got {arr.size}")
            if nnz and not (arr > 0).all():
                p = int(np.argmax(~(arr > 0)))
                raise FormsimError(name, f"entry [{p}] is {arr[p]:g}; must be > 0")
        rows = np.repeat(np.arange(n, dtype=np.int64), steps)
        if nnz:
            bad = np.flatnonzero((idx < 0) | (idx >= n))
            if bad.size:
                p = int(bad[0])
                raise FormsimError("indices", f"entry [{p}] ({idx[p]}) is out of range 0..{n - 1}")
            loops = np.flatnonzero(idx == rows)
            if loops.size:
                p = int(loops[0])
                raise FormsimError("indices", f"entry [{p}] is a self-loop of agent {rows[p]}")
            order = np.lexsort((idx, rows))
            idx, w, h = idx[order], w[order], h[order]
            dup = np.flatnonzero(idx[1:] == idx[:-1]) if nnz > 1 else np.zeros(0, int)
            dup = dup[rows[dup + 1] == rows[dup]]
            if dup.size:
                i = int(rows[dup[0]])
                raise FormsimError("indices", f"row {i} lists agent {idx[dup[0]]} twice")
            key = rows * n + idx
            rkey = idx * n + rows
            pos = np.minimum(np.searchsorted(key, rkey), nnz - 1)
            both = key[pos] == rkey
            mism = np.flatnonzero(both & ~np.isclose(h, h[pos], rtol=1e-12, atol=0.0))
            if mism.size:
                p = int(mism[0])
                raise FormsimError(
                    "distances",
                    f"h[{rows[p]}][{idx[p]}] = {h[p]:g} but h[{idx[p]}][{rows[p]}] = "
                    f"{h[pos[p]]:g}; desired distances must be symmetric",
                )
        self.a = real_scalar("a", a, nonnegative=True)
        self.beta = real_scalar("beta", beta, nonnegative=True)
        self.gamma = real_scalar("gamma", gamma, nonnegative=True)
        self.kernel = _kernel_code(kernel)
        c, r, big_r = self._obstacles(centers, radius, detection_radius, d)
        lo, cs, shape, start, items = _build_cells(c, big_r, d)
        self.n, self.dim = n, d
        self.indptr, self.indices = _frozen(ptr), _frozen(idx)
        self.weights, self.distances = _frozen(w), _frozen(h)
        self.centers, self.radius, self.detection_radius = _frozen(c), _frozen(r), _frozen(big_r)
        self.cell_lo, self.cell_size, self.cell_shape = _frozen(lo), float(cs), _frozen(shape)
        self.cell_start, self.cell_items = _frozen(start), _frozen(items)
        self._g = (
            self.indptr,
            self.indices,
            self.weights,
            self.distances,
            self.centers,
            _frozen(r * r),
            _frozen(big_r * big_r),
            self.cell_lo,
            self.cell_shape,
            self.cell_start,
            self.cell_items,
        )
        self._steppers = {}

    @staticmethod
    def _obstacles(centers, radius, detection_radius, d):
        given = [x is not None for x in (centers, radius, detection_radius)]
        if not any(given):
            return np.zeros((0, d)), np.zeros(0), np.zeros(0)
        if not all(given):
            raise FormsimError("centers", "give centers, radius and detection_radius together")
        c = real_array("centers", centers)
        if c.size == 0:
            c = c.reshape(0, d)
        if c.ndim != 2 or c.shape[1] != d:
            raise FormsimError("centers", f"must have shape (m, {d}), got {c.shape}")
        m = c.shape[0]
        r = real_array("radius", radius, ndim=1).reshape(-1)
        big_r = real_array("detection_radius", detection_radius, ndim=1).reshape(-1)
        for name, arr in (("radius", r), ("detection_radius", big_r)):
            if arr.size != m:
                raise FormsimError(name, f"needs {m} entries (one per obstacle), got {arr.size}")
        bad = np.flatnonzero(~(r > 0))
        if bad.size:
            k = int(bad[0])
            raise FormsimError(f"radius[{k}]", f"({r[k]:g}) must be positive")
        bad = np.flatnonzero(~(big_r > r))
        if bad.size:
            k = int(bad[0])
            raise FormsimError(
                f"detection_radius[{k}]", f"({big_r[k]:g}) must exceed radius ({r[k]:g})"
            )
        return c, r, big_r

    # -- constructors -------------------------------------------------------
    @classmethod
    def from_template(
        cls,
        points,
        k: int = 6,
        *,
        a: float,
        beta: float,
        gamma: float,
        obstacles=(),
        kernel="log-inverse-square",
        weight: float = 1.0,
    ) -> SparseSwarm:
        """A swarm whose formation is the template ``points`` ``(n, d)``, on a kNN graph.

        Every agent is joined to its ``k`` nearest template neighbours (``scipy.spatial.cKDTree``)
        and the union is taken, so the graph is symmetric (``a_ij = a_ji = weight``) with at
        least ``k`` neighbours per agent; ``h_ij`` are the template distances on the edges.

        Guarantee: the graph is **connected** (if the kNN union is not, the closest pair
        of points between the smallest component and the rest is joined, repeatedly). It
        is not checked for rigidity: for points in general position, ``k = 6`` in 2-D gives
        a (generically) rigid graph in practice, but collinear or otherwise degenerate
        templates may not be rigid, and then ``h`` on the edges does not fix the shape.

        Parameters
        ----------
        points
            Template ``(n, d)``, pairwise distinct.
        k
            Neighbours per agent, ``1 <= k <= n - 1``.
        a, beta, gamma, kernel
            As for :class:`SparseSwarm`.
        obstacles
            A sequence of :class:`formsim.Obstacle`, an ``ObstacleField``, or the tuple
            ``(centers, radius, detection_radius)`` of arrays.
        weight
            ``a_ij`` on every edge (> 0).
        """
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        from scipy.spatial import cKDTree

        p = real_array("points", points, ndim=2)
        n, d = p.shape
        if n < 2 or d < 1:
            raise FormsimError(
                "points", f"needs at least 2 points of dimension >= 1, got {p.shape}"
            )
        k = integer("k", k, minimum=1)
        if k > n - 1:
            raise FormsimError("k", f"({k}) must be at most n - 1 = {n - 1}")
        wgt = real_scalar("weight", weight, positive=True)
        tree = cKDTree(p)
        dist, nb = tree.query(p, k=k + 1)
        if (dist[:, 1] <= 1e-12 * max(1.0, float(np.abs(p).max()))).any():
            i = int(np.argmax(dist[:, 1] <= 1e-12 * max(1.0, float(np.abs(p).max()))))
            raise FormsimError("points", f"point {i} coincides with another; points must differ")
        rows = np.repeat(np.arange(n), k)
        cols = nb[:, 1:].reshape(-1)
        # The query returns the point itself first unless ties put another point there.
        keep = cols != rows
        rows, cols = rows[keep], cols[keep]
        rows, cols = np.concatenate([rows, cols]), np.concatenate([cols, rows])
        while True:
            g = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()
            ncomp, label = connected_components(g, directed=False)
            if ncomp == 1:
                break
            sizes = np.bincount(label)
            small = int(np.argmin(sizes))
            inside = np.flatnonzero(label == small)
            outside = np.flatnonzero(label != small)
            dd, jj = cKDTree(p[outside]).query(p[inside], k=1)
            b = int(np.argmin(dd))
            i, j = int(inside[b]), int(outside[jj[b]])
            rows = np.concatenate([rows, [i, j]])
            cols = np.concatenate([cols, [j, i]])
        g.sum_duplicates()
        g.sort_indices()
        indptr, indices = g.indptr.astype(np.int64), g.indices.astype(np.int64)
        r_ = np.repeat(np.arange(n), np.diff(indptr))
        h = np.sqrt(((p[r_] - p[indices]) ** 2).sum(-1))
        c, r, big_r = _obstacle_arrays(obstacles, d)
        return cls(
            indptr,
            indices,
            np.full(indices.size, wgt),
            h,
            dim=d,
            a=a,
            beta=beta,
            gamma=gamma,
            kernel=kernel,
            centers=c,
            radius=r,
            detection_radius=big_r,
        )

    @classmethod
    def from_scenario(cls, scenario) -> SparseSwarm:
        """The sparse form of a :class:`formsim.Scenario` with ``formation.pairs = "graph"``.

        Dense adjacency to CSR (``a_ij > 0``), ``h_ij`` from ``formation.distances`` on the
        edges, gains, kernel and obstacles as given. The scenario's own positions and
        velocities are the natural initial state (``scenario.positions``, ...).

        Raises
        ------
        FormsimError
            For ``pairs = "all"``, a protocol other than ``"paper"``, saturation, a
            reference term, a user kernel or ``collision_distance > 0``.
        """
        if scenario.pairs != "graph":
            raise FormsimError(
                "formation.pairs",
                f"({scenario.pairs!r}) must be 'graph': the sparse path sums over graph edges",
            )
        p = scenario.protocol
        if p.name != "paper":
            raise FormsimError("protocol.name", f"({p.name!r}) the sparse path runs only 'paper'")
        if scenario.actuator.u_max is not None:
            raise FormsimError("actuator.u_max", "saturation is not supported by the sparse path")
        if scenario.reference is not None:
            raise FormsimError(
                "reference", "the reference term is not supported by the sparse path"
            )
        if scenario.collision_distance > 0:
            raise FormsimError(
                "events.collision_distance",
                "agent-agent contact events are not supported by the sparse path; set it to 0",
            )
        if not isinstance(p.kernel, str | Kernel):
            raise FormsimError("protocol.kernel", f"({p.kernel!r}) must be a named kernel")
        try:
            code = _kernel_code(p.kernel)
        except FormsimError as exc:
            raise exc.with_prefix("protocol") from None
        adj = np.asarray(scenario.graph.adjacency, dtype=float)
        n = adj.shape[0]
        mask = adj > 0
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(mask.sum(axis=1), out=indptr[1:])
        rows, cols = np.nonzero(mask)  # row-major: sorted by row, then column
        field_ = ObstacleField(scenario.obstacles, scenario.dim)
        return cls(
            indptr,
            cols,
            adj[rows, cols],
            scenario.formation.distances[rows, cols],
            dim=scenario.dim,
            a=p.a,
            beta=p.beta,
            gamma=p.gamma,
            kernel=code,
            centers=field_.centers,
            radius=field_.radius,
            detection_radius=field_.detection_radius,
        )

    # -- properties ---------------------------------------------------------
    @property
    def nnz(self) -> int:
        """Number of edges (CSR entries)."""
        return int(self.indices.size)

    @property
    def n_obstacles(self) -> int:
        return int(self.centers.shape[0])

    @property
    def kernel_name(self) -> str:
        return {v: k for k, v in KERNEL_CODES.items()}[self.kernel]

    @property
    def nbytes(self) -> int:
        """Bytes held by the swarm's arrays (graph, obstacles, cell list)."""
        return int(
            sum(a.nbytes for a in self._g) + self.radius.nbytes + self.detection_radius.nbytes
        )

    @property
    def state_size(self) -> int:
        """Length ``2 n d`` of the flat state ``y``."""
        return 2 * self.n * self.dim

    def pack(self, x, v, *, names: tuple[str, str] = ("x", "v")) -> np.ndarray:
        """``y = [x.ravel(), v.ravel()]`` from ``(n, d)`` positions and velocities."""
        x = self._state_part(names[0], x)
        v = self._state_part(names[1], v)
        return np.concatenate([x.ravel(), v.ravel()])

    def unpack(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Views ``x, v`` of shape ``(..., n, d)`` into ``y``."""
        m = self.n * self.dim
        shape = y.shape[:-1] + (self.n, self.dim)
        return y[..., :m].reshape(shape), y[..., m:].reshape(shape)

    def _state_part(self, name, arr) -> np.ndarray:
        arr = real_array(name, arr, ndim=2)
        if arr.shape != (self.n, self.dim):
            raise FormsimError(name, f"must have shape ({self.n}, {self.dim}), got {arr.shape}")
        return arr

    def nearby_obstacles(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Candidate obstacles of points ``x`` ``(p, d)`` from the cell list, as CSR.

        Row ``i`` lists the obstacles filed in point ``i``'s cell: a superset of those with
        ``||x_i - O_k|| <= R_k``. Returns ``(indptr (p + 1,), indices)``.
        """
        x = np.ascontiguousarray(real_array("x", x, ndim=2))
        if x.shape[1] != self.dim:
            raise FormsimError("x", f"must have {self.dim} columns, got {x.shape[1]}")
        cells = _cells_of_points(x, self.cell_lo, 1.0 / self.cell_size, self.cell_shape)
        start = np.where(cells >= 0, self.cell_start[np.maximum(cells, 0)], 0)
        stop = np.where(cells >= 0, self.cell_start[np.maximum(cells, 0) + 1], 0)
        counts = stop - start
        indptr = np.zeros(x.shape[0] + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        idx = np.concatenate(
            [self.cell_items[s:e] for s, e in zip(start, stop, strict=True)] or [np.zeros(0, int)]
        )
        return indptr, idx.astype(np.int64)

    def stepper(self, parallel: bool | None = None) -> Stepper:
        """A cached :class:`Stepper` for this swarm (one per threading mode)."""
        mode = self.n >= PARALLEL_MIN_AGENTS if parallel is None else bool(parallel)
        st = self._steppers.get(mode)
        if st is None:
            st = self._steppers[mode] = Stepper(self, parallel=mode)
        return st

    def __repr__(self) -> str:
        return (
            f"SparseSwarm(n={self.n}, dim={self.dim}, edges={self.nnz}, "
            f"obstacles={self.n_obstacles}, kernel={self.kernel_name!r})"
        )


# ----------------------------------------------------------------------------------
# right-hand side and RK4
# ----------------------------------------------------------------------------------


def _as_state(swarm: SparseSwarm, y, name: str = "y") -> np.ndarray:
    y = np.asarray(y)
    if y.shape != (swarm.state_size,):
        raise FormsimError(name, f"must have shape ({swarm.state_size},) = 2 n d, got {y.shape}")
    return np.ascontiguousarray(y, dtype=np.float64)


def _as_out(swarm: SparseSwarm, out) -> np.ndarray:
    if out is None:
        return np.empty(swarm.state_size)
    if (
        not isinstance(out, np.ndarray)
        or out.dtype != np.float64
        or out.shape != (swarm.state_size,)
        or not out.flags.c_contiguous
        or not out.flags.writeable
    ):
        raise FormsimError(
            "out", f"must be a writable contiguous float64 array of shape ({swarm.state_size},)"
        )
    return out


# Classical RK4 builds each stage from the previous slope alone: the subdiagonal of RK4.A
# (0.5, 0.5, 1), which tests/test_backend_sparse.py checks is all of A.
_RK4_STAGES = tuple(float(RK4.A[s, s - 1]) for s in range(1, 4))


class Stepper:
    """Fixed-step RK4 for a :class:`SparseSwarm`, with its work arrays allocated once.

    A step allocates nothing of size ``n``: the stages live in ``k1 .. k4`` and ``tmp``.
    ``parallel=None`` uses threads from :data:`PARALLEL_MIN_AGENTS` agents.
    """

    def __init__(self, swarm: SparseSwarm, parallel: bool | None = None):
        self.swarm = swarm
        self.parallel = swarm.n >= PARALLEL_MIN_AGENTS if parallel is None else bool(parallel)
        m = swarm.state_size
        self.k1, self.k2, self.k3, self.k4, self.tmp = (np.empty(m) for _ in range(5))
        self._f, self._axpy, self._comb = _PARALLEL if self.parallel else _SERIAL
        s = swarm
        dtag = (0,) * s.dim  # the kernels read d = len(dtag) as a compile-time constant
        self._args = (s.n, dtag, s._g, 2.0 * s.a, s.beta, s.kernel, s.gamma, 1.0 / s.cell_size)

    @property
    def nbytes(self) -> int:
        return 5 * self.k1.nbytes

    def rhs(self, y: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``dy/dt`` into ``out`` (no checks: ``y`` and ``out`` contiguous float64)."""
        self._f(y, out, *self._args)
        return out

    def step(self, y, dt: float, out=None) -> np.ndarray:
        """One classical RK4 step of size ``dt`` from ``y``; ``out`` may be ``y`` itself."""
        y = _as_state(self.swarm, y)
        out = _as_out(self.swarm, out)
        h = float(dt)
        f, args, axpy = self._f, self._args, self._axpy
        k1, k2, k3, k4, tmp = self.k1, self.k2, self.k3, self.k4, self.tmp
        a21, a32, a43 = _RK4_STAGES
        f(y, k1, *args)
        axpy(tmp, y, a21 * h, k1)
        f(tmp, k2, *args)
        axpy(tmp, y, a32 * h, k2)
        f(tmp, k3, *args)
        axpy(tmp, y, a43 * h, k3)
        f(tmp, k4, *args)
        self._comb(out, y, h, k1, k2, k3, k4)
        return out

    def check(self, y) -> tuple[int, int, int, float]:
        """``(code, agent, obstacle, clearance)``: 0 fine, 1 non-finite, 2 inside an obstacle."""
        s = self.swarm
        code, i, k, c = _check_state(y, s.n, s.dim, s._g, 1.0 / s.cell_size)
        return int(code), int(i), int(k), float(c)


def rhs(y, swarm: SparseSwarm, out=None, *, parallel: bool | None = None) -> np.ndarray:
    """``dy/dt`` of the closed loop at the flat state ``y`` ``(2 n d,)``."""
    y = _as_state(swarm, y)
    out = _as_out(swarm, out)
    return swarm.stepper(parallel).rhs(y, out)


def rk4_step(y, dt: float, swarm: SparseSwarm, out=None, *, parallel=None) -> np.ndarray:
    """One RK4 step of size ``dt`` (the swarm's cached :class:`Stepper`; ``out`` may be ``y``)."""
    return swarm.stepper(parallel).step(y, dt, out)


# ----------------------------------------------------------------------------------
# simulation
# ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SparseResult:
    """A sparse run.

    Attributes
    ----------
    t : ndarray, shape (T,)
        Sample times: every ``every``-th step end from 0, and the last state reached
        (``t_final``, or the last finite state before an event).
    x, v : ndarray, shape (T, n, d)
    status : {"ok", "collision", "diverged"}
    message : str
    event : EventInfo or None
        For ``"collision"``: kind ``"obstacle"``, the first step end with ``δ <= r``, the
        agent, the obstacle and that state. For ``"diverged"``: kind ``"nonfinite"``, the
        start of the failed step, the first non-finite agent and the last finite state.
    stats : dict
        ``nsteps``, ``wall_time`` (s), ``parallel``.
    """

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    status: str
    message: str
    event: EventInfo | None
    stats: dict = field(default_factory=dict)


def simulate_sparse(
    swarm: SparseSwarm,
    x0,
    v0,
    t_final: float,
    dt: float,
    *,
    every: int = 1,
    parallel: bool | None = None,
    progress: Callable[[float], None] | None = None,
) -> SparseResult:
    """Integrate the sparse closed loop with fixed-step RK4 from ``(x0, v0)``.

    Step ends are ``k dt`` (the last step shortened to end at ``t_final``), as in
    :func:`formsim.simulate` with ``method = "rk4"``. After each step the state is
    checked: a non-finite value ends the run as ``"diverged"``, an agent at ``δ <= r`` of
    an obstacle as ``"collision"``. Stored samples are finite and strictly before the
    event. Memory: ``T x 2 n d`` floats for the samples, so choose ``every`` for large ``n``.
    """
    t_final = real_scalar("t_final", t_final, positive=True)
    dt = real_scalar("dt", dt, positive=True)
    every = integer("every", every, minimum=1)
    y = swarm.pack(x0, v0, names=("x0", "v0"))
    st = swarm.stepper(parallel)
    code, i, k, clear = st.check(y)
    if code == 2:
        raise FormsimError(
            f"x0[{i}]",
            f"agent {i} starts inside obstacle {k} (clearance {clear:.4g} m); move it out",
        )
    nsteps = fixed_step_count(t_final, dt)
    n_samples = nsteps // every + 2
    ts = np.empty(n_samples)
    xs = np.empty((n_samples, swarm.n, swarm.dim))
    vs = np.empty_like(xs)

    def store(j, t, y):
        ts[j] = t
        xs[j], vs[j] = swarm.unpack(y)

    store(0, 0.0, y)
    n_out = 1
    y_new = np.empty_like(y)
    t = 0.0
    outcome, event = Outcome.REACHED_T_FINAL, None
    status, message = outcome.result_status, outcome.message()
    start = _time.perf_counter()
    done = 0
    for step in range(1, nsteps + 1):
        t_new = fixed_step_end(0.0, step, dt, t_final)
        st.step(y, t_new - t, out=y_new)
        code, i, k, clear = st.check(y_new)
        if code == 1:
            xb, vb = swarm.unpack(y.copy())
            event = EventInfo("nonfinite", t, (i,), None, xb, vb)
            outcome = Outcome.STEP_DIVERGED
            status, message = outcome.result_status, outcome.message(t0=t, t1=t_new, agent=i)
            break
        if code == 2:
            xe, ve = swarm.unpack(y_new.copy())
            event = EventInfo("obstacle", t_new, (i,), k, xe, ve)
            outcome = Outcome.STEP_END_OBSTACLE
            status = outcome.result_status
            message = outcome.message(
                t=t_new,
                agent=i,
                obstacle=k,
                distance=clear + swarm.radius[k],
                radius=swarm.radius[k],
            )
            break
        y, y_new = y_new, y
        t = t_new
        done = step
        if step % every == 0 or step == nsteps:
            store(n_out, t, y)
            n_out += 1
        if progress is not None:
            progress(t)
    if status != "ok" and ts[n_out - 1] != t:
        store(n_out, t, y)  # the last finite state before the event
        n_out += 1
    wall = _time.perf_counter() - start
    return SparseResult(
        ts[:n_out],
        xs[:n_out],
        vs[:n_out],
        status,
        message,
        event,
        {"nsteps": done, "wall_time": wall, "parallel": st.parallel},
    )


# Every cached kernel above is keyed on all the compiled sources (backends._cache).
stamp(globals())
stamp({f"kernel{k}": f for k, f in enumerate(_SERIAL + _PARALLEL)})

"""Per-sample series of a sparse run (:mod:`formsim.backends.sparse`): compiled, with a numpy twin.

One pass per stored sample over the CSR graph and the obstacle cell list of a
:class:`~formsim.backends.sparse.SparseSwarm` gives, in ``O(N k)`` time and memory:

* the paper's terms (docs/equations.md §§5-7), as the sparse right-hand side sums them:
  formation ``u^x_i = -Σ_j a_ij 2a φ'(s_ij, h_ij) (x_i - x_j)`` over the graph's edges
  (eqs. 9-10, ``pairs = "graph"``), velocity ``u^v_i = -Σ_j a_ij Ψ(v_i - v_j)``
  (eqs. 11-12), obstacle ``u^o_i = -Σ_{k: δ_ik <= R_k} ∇U_k(x_i)`` (eqs. 13-15), and their
  sum ``u``, bit for bit the engine's ``dv/dt`` (same operations in the same order);
* ``V`` of eq. (17) with the formation potential over the edges
  (``1/2 Σ_edges a_ij a φ(s_ij, h_ij)``), and ``dV/dt = Σ_i v_i · u^v_i`` (no filter, no
  reference: the sparse engine has neither; docs/equations.md §9);
* the formation error over the edges ``max_edges | ||x_i - x_j|| - h_ij |``, the velocity
  disagreement ``max_i ||v_i - mean v||``, ``Σ_i ||u_i||²``, ``max_i ||u_i||``, whether an
  agent is within a detection radius, and whether every term and ``V`` is finite.

The minimum pair distance and the per-obstacle clearance need nearest neighbours, not
edges: :func:`formsim.backends.sparse_run.sparse_series` takes them from one
``scipy.spatial.cKDTree`` of the agents per sample (queried at the agents, ``k = 2``, and at
the obstacle centres, ``k = 1``), so 1,000 obstacles and 100,000 agents never make an
``m x n`` array.

:func:`sample_numpy` is the readable twin of :func:`sample_compiled` (tests/test_swarm.py
pins them together, and both to the dense protocol's terms, to 1e-10).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..model.potentials import KERNELS, obstacle_potential, obstacle_potential_ds
from ._cache import stamp
from .series import _obstacle_u, _theta
from .sparse import _JIT, _cell_of, _kernel_ds, _obstacle_ds2, _velocity_gain

__all__ = ["TERMS", "NSCAL", "sample_compiled", "sample_numpy"]

#: The terms, in the order of the ``terms`` array (as ``PaperProtocol.terms``).
TERMS = ("formation", "velocity", "obstacle")
#: Per-sample scalars of :func:`sample_compiled`: V, dV/dt, formation error over edges,
#: velocity disagreement, Σ||u_i||², max ||u_i||, inside a detection zone (0/1), finite (0/1).
NSCAL = 8


@njit(**_JIT)
def _one_sample(x, v, g, a2, a, beta, kernel, gamma, inv_cs, terms, u, scal, k):
    """Sample ``k``: terms into ``terms[:, k]``, ``u`` into ``u[k]``, scalars into ``scal[k]``.

    ``x``, ``v``: ``(n, d)``. ``g``: :attr:`SparseSwarm._g`. The sums of ``u`` are those of
    the sparse ``rhs_kernel``, in its order (its association included).
    """
    indptr, indices, w, h, centers, r2, big_r2, lo, shape, cstart, citems = g
    n, d = x.shape
    flat = x.ravel()
    mean = np.zeros(d)
    for i in range(n):
        for c in range(d):
            mean[c] += v[i, c]
    for c in range(d):
        mean[c] = mean[c] / n
    finite = True
    kinetic, pot, opot, rate, un2, umax, ef, ev = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    zone = False
    fx = np.empty(d)
    fv = np.empty(d)
    fo = np.empty(d)
    ui = np.empty(d)
    dx = np.empty(d)
    dv = np.empty(d)
    for i in range(n):
        for c in range(d):
            fx[c] = 0.0
            fv[c] = 0.0
            fo[c] = 0.0
            ui[c] = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            s = 0.0
            e2 = 0.0
            for c in range(d):
                dx[c] = x[i, c] - x[j, c]
                dv[c] = v[i, c] - v[j, c]
                s += dx[c] * dx[c]
                e2 += dv[c] * dv[c]
            cf = (a2 * w[p]) * _kernel_ds(kernel, s, h[p])
            cv = _velocity_gain(beta * w[p], e2)
            for c in range(d):
                ui[c] -= cf * dx[c] + cv * dv[c]
                fx[c] -= cf * dx[c]
                fv[c] -= cv * dv[c]
            pot += (a * w[p]) * _theta(kernel, s, h[p])
            ef = max(ef, abs(math.sqrt(s) - h[p]))
        cell = _cell_of(flat, i * d, d, lo, inv_cs, shape)
        if cell >= 0:
            for q in range(cstart[cell], cstart[cell + 1]):
                o = citems[q]
                qq = 0.0
                for c in range(d):
                    dx[c] = x[i, c] - centers[o, c]
                    qq += dx[c] * dx[c]
                if qq <= big_r2[o]:
                    zone = True
                    cf = _obstacle_ds2(gamma, r2[o], big_r2[o], qq)
                    for c in range(d):
                        ui[c] -= cf * dx[c]
                        fo[c] -= cf * dx[c]
                    opot += _obstacle_u(gamma, r2[o], big_r2[o], qq)
        ss = 0.0
        big = 0.0
        e2 = 0.0
        for c in range(d):
            terms[0, k, i, c] = fx[c]
            terms[1, k, i, c] = fv[c]
            terms[2, k, i, c] = fo[c]
            u[k, i, c] = ui[c]
            finite = finite and math.isfinite(fx[c]) and math.isfinite(fv[c])
            finite = finite and math.isfinite(fo[c]) and math.isfinite(ui[c])
            ss += ui[c] * ui[c]
            big = max(big, abs(ui[c]))
            rate += v[i, c] * fv[c]
            kinetic += v[i, c] * v[i, c]
            e = v[i, c] - mean[c]
            e2 += e * e
        un2 += ss
        norm = math.sqrt(ss)
        if math.isinf(norm) and math.isfinite(big):  # the squares overflowed, not the norm
            acc = 0.0
            for c in range(d):
                r = ui[c] / big
                acc += r * r
            norm = big * math.sqrt(acc)
        umax = max(umax, norm)
        ev = max(ev, math.sqrt(e2))
    lyap = 0.5 * kinetic + 0.5 * pot + opot
    scal[k, 0] = lyap
    scal[k, 1] = rate
    scal[k, 2] = ef
    scal[k, 3] = ev
    scal[k, 4] = un2
    scal[k, 5] = umax
    scal[k, 6] = 1.0 if zone else 0.0
    scal[k, 7] = 1.0 if (finite and math.isfinite(lyap)) else 0.0


@njit(parallel=True, **_JIT)
def _samples(X, Vel, g, a2, a, beta, kernel, gamma, inv_cs, terms, u, scal):
    """Every stored sample, ``prange`` over samples (each writes its own rows)."""
    for k in prange(X.shape[0]):
        _one_sample(X[k], Vel[k], g, a2, a, beta, kernel, gamma, inv_cs, terms, u, scal, k)


def sample_compiled(swarm, x: np.ndarray, v: np.ndarray):
    """The edge-and-cell-list series of stored samples, compiled.

    Parameters
    ----------
    swarm : SparseSwarm
    x, v : ndarray, shape (T, n, d)
        Positions (m) and velocities (m/s) at the stored samples.

    Returns
    -------
    terms : ndarray, shape (3, T, n, d)
        The terms of :data:`TERMS` (m/s²).
    u : ndarray, shape (T, n, d)
        Their sum as the engine computes ``dv/dt`` (m/s²).
    scal : ndarray, shape (T, NSCAL)
        See :data:`NSCAL`.
    """
    T, n, d = x.shape
    terms = np.empty((len(TERMS), T, n, d))
    u = np.empty((T, n, d))
    scal = np.empty((T, NSCAL))
    s = swarm
    args = (s._g, 2.0 * s.a, s.a, s.beta, s.kernel, s.gamma, 1.0 / s.cell_size)
    with np.errstate(all="ignore"):
        _samples(np.ascontiguousarray(x), np.ascontiguousarray(v), *args, terms, u, scal)
    return terms, u, scal


def sample_numpy(swarm, x: np.ndarray, v: np.ndarray):
    """The readable twin of :func:`sample_compiled` (same returns), one sample at a time.

    Edges as arrays (``rows``, ``indices``), sums over them with ``np.add.at``; obstacles
    through the same cell list (:meth:`SparseSwarm.nearby_obstacles`), so memory is
    ``O(N k)`` per sample.
    """
    s = swarm
    T, n, d = x.shape
    rows = np.repeat(np.arange(n), np.diff(s.indptr))
    cols, w, h = s.indices, s.weights, s.distances
    name = {code: k for k, code in _kernel_codes().items()}[s.kernel]
    kern = KERNELS[name]()
    terms = np.zeros((len(TERMS), T, n, d))
    u = np.empty((T, n, d))
    scal = np.empty((T, NSCAL))
    with np.errstate(all="ignore"):
        for k in range(T):
            xk, vk = x[k], v[k]
            dx, dv = xk[rows] - xk[cols], vk[rows] - vk[cols]
            sq = np.einsum("ij,ij->i", dx, dx)
            e2 = np.einsum("ij,ij->i", dv, dv)
            cf = (2.0 * s.a * w) * kern.ds(sq, h)
            cv = (s.beta * w) / (1.0 + e2)
            np.add.at(terms[0, k], rows, -cf[:, None] * dx)
            np.add.at(terms[1, k], rows, -cv[:, None] * dv)
            ptr, obs = s.nearby_obstacles(xk)
            agent = np.repeat(np.arange(n), np.diff(ptr))
            do = xk[agent] - s.centers[obs]
            q = np.einsum("ij,ij->i", do, do)
            near = q <= s.detection_radius[obs] ** 2
            agent, obs, do, q = agent[near], obs[near], do[near], q[near]
            r, big_r = s.radius[obs], s.detection_radius[obs]
            co = 2.0 * obstacle_potential_ds(q, r, big_r, s.gamma)
            np.add.at(terms[2, k], agent, -co[:, None] * do)
            u[k] = terms[0, k] + terms[1, k] + terms[2, k]
            kinetic = float(np.einsum("ij,ij->", vk, vk))
            pot = float((s.a * w * kern.value(sq, h)).sum())
            opot = float(obstacle_potential(q, r, big_r, s.gamma).sum())
            lyap = 0.5 * kinetic + 0.5 * pot + opot
            ef = float(np.abs(np.sqrt(sq) - h).max()) if sq.size else 0.0
            ev = float(np.linalg.norm(vk - vk.mean(axis=0), axis=1).max())
            norms = np.linalg.norm(u[k], axis=1)
            finite = bool(np.isfinite(terms[:, k]).all() and np.isfinite(u[k]).all())
            scal[k] = (
                lyap,
                float(np.einsum("ij,ij->", vk, terms[1, k])),
                ef,
                ev,
                float((u[k] * u[k]).sum()),
                float(norms.max()),
                1.0 if near.any() else 0.0,
                1.0 if finite and np.isfinite(lyap) else 0.0,
            )
    return terms, u, scal


def _kernel_codes():
    from ..model.potentials import KERNEL_CODES

    return KERNEL_CODES


# Every cached kernel above is keyed on all the compiled sources (backends._cache).
stamp(globals())

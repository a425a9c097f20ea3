"""Compiled (numba) twin of :mod:`formsim.model.shapes`: closest points, features and the
exact minimum of the squared distance along a polynomial curve (docs/equations.md §7).

It mirrors :meth:`Shape.closest <formsim.model.shapes.Shape.closest>`,
:meth:`Shape.feature <formsim.model.shapes.Shape.feature>` and
:meth:`Shape.step_min <formsim.model.shapes.Shape.step_min>` feature for feature, in the
same order and with the same tie rule, on the padded arrays of
:func:`~formsim.model.shapes.pack_shapes` (a :class:`~formsim.model.shapes.ShapePack`,
``pk``); ``tests/test_shapes.py`` pins the two together. Entry points:
:func:`shape_closest`, :func:`shape_feature`, :func:`shape_step_min` and
:func:`step_scratch`, which sizes the step minimum's workspace.

The kernels allocate nothing (they run without numba's reference counting, ``_HOT``),
release the GIL and recurse nowhere (numba cannot cache recursion). Where the numpy twin
calls ``numpy.roots``, :func:`_roots01` finds the real roots of a polynomial on ``[0, 1]``
along its derivative chain (Yuksel 2022, "High-Performance Polynomial Root Finding for
Graphics"): the sign-change roots of ``p'`` cut ``[0, 1]`` into pieces where ``p`` is
monotone, so each piece holds at most one root, found by Newton's method kept inside a
bracket that bisection shrinks. It walks the chain from the linear derivative up. A
double root (no sign change) is not reported, and need not be: a touching root of
``f'`` is an inflection of ``f``, not a minimum, and one of a restriction ``g`` does not
change where ``g >= 0``. A root at an end of ``[0, 1]`` is not reported either; the ends
are candidates anyway. A root exactly at the end of a piece is reported, once.

The search is the numpy twin's, pruned: it starts from the true ``δ²`` at ``u = 0`` and
``u = 1`` and skips a feature whose squared distance cannot go below the best so far on
``[0, 1]`` (its least Bernstein coefficient), which changes no result. The numpy twin
keeps every root's real part while this one keeps the sign changes, so their candidate
sets differ by spurious candidates only: the minima agree to rounding (a few 1e-15
relative in the tests), the minimisers where the minimum is unique and not flat.

The kind and feature codes are literals here (numba freezes a global into its cache, and
the cache stamp does not cover ``model/shapes.py``); a test pins them to
:data:`~formsim.model.shapes.FEATURE_CODES`, and :data:`FEATURE_TOL` likewise.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..model.shapes import ShapePack
from ._cache import stamp
from ._shared import _HOT

__all__ = [
    "params_pack",
    "shape_closest",
    "shape_feature",
    "shape_step_min",
    "step_scratch",
    "FEATURE_TOL",
]

_KW = {**_HOT, "nogil": True, "boundscheck": False}

# The feature codes of model.shapes.FEATURE_CODES and its restriction slack.
_INSIDE, _VERTEX, _EDGE, _FACE = 0, 1, 2, 3
FEATURE_TOL = 1e-12
_EPS = 2.220446049250313e-16

# Rows of the step-minimum workspace (step_scratch): the squared distance f, its
# derivative, three restrictions g, the cuts of [0, 1], the critical points of f, the
# two ping-pong rows of the root finder, then d rows of a vector polynomial and the
# derivative chain.
_F, _DF, _G0, _CUT, _CRIT, _RA, _RB, _OUT, _P = 0, 1, 2, 5, 6, 7, 8, 9, 10


@njit(inline="always", **_KW)
def params_pack(p):
    """The :class:`~formsim.model.shapes.ShapePack` of the compiled parameters' flat shape
    fields (``sh_kind`` ... ``sh_b`` of :class:`formsim.backends.dense.CompiledParams`,
    kept flat there: a parallel kernel takes no tuple inside its arguments' tuples)."""
    return ShapePack(
        p.sh_kind,
        p.sh_nv,
        p.sh_vert,
        p.sh_ne,
        p.sh_edges,
        p.sh_nf,
        p.sh_faces,
        p.sh_normals,
        p.sh_nh,
        p.sh_A,
        p.sh_b,
    )


def step_scratch(q: int, d: int) -> np.ndarray:
    """The workspace :func:`shape_step_min` needs for curves of degree ``<= q`` in ``d``-D.

    Returns
    -------
    numpy.ndarray
        ``(2q + d + 11, 3q + 3)`` float64, contents irrelevant.
    """
    return np.zeros((_P + d + 2 * q + 1, 3 * q + 3))


@njit(**_KW)
def _horner(W, row, deg, x):
    """``Σ_{k <= deg} W[row, k] x^k``."""
    s = W[row, deg]
    for k in range(deg - 1, -1, -1):
        s = s * x + W[row, k]
    return s


@njit(**_KW)
def _bracketed_root(W, row, deg, a, b, pa):
    """The root in ``(a, b)`` of the polynomial in ``W[row]`` (degree ``deg``, its
    derivative in ``W[row + 1]``), given a sign change with ``p(a) = pa``: Newton's step,
    replaced by bisection whenever it would leave the bracket."""
    neg = pa < 0.0
    x = 0.5 * (a + b)
    for _ in range(200):
        px = _horner(W, row, deg, x)
        if px == 0.0:
            return x
        if (px < 0.0) == neg:
            a = x
        else:
            b = x
        dpx = _horner(W, row + 1, deg - 1, x)
        xn = x - px / dpx if dpx != 0.0 else 0.5 * (a + b)
        if not (a < xn < b):
            xn = 0.5 * (a + b)
        if abs(xn - x) <= 2.0 * _EPS * max(1.0, abs(x)) or b - a <= 2.0 * _EPS:
            return xn
        x = xn
    return x


@njit(**_KW)
def _roots01(W, src, deg, chain, out):
    """Write the sign-change roots in ``(0, 1)`` of ``Σ_k W[src, k] u^k`` (degree <=
    ``deg``), ascending, into ``W[out]``; return how many. Uses rows ``chain .. chain +
    deg - 1`` and ``_RA``, ``_RB``."""
    m = deg
    while m > 0 and W[src, m] == 0.0:
        m -= 1
    if m == 0:
        return 0
    for j in range(m + 1):
        W[chain, j] = W[src, j]
    for lev in range(1, m):  # level lev: the lev-th derivative, degree m - lev
        for j in range(m - lev + 1):
            W[chain + lev, j] = (j + 1) * W[chain + lev - 1, j + 1]
    cur, n = _RA, 0
    c0, c1 = W[chain + m - 1, 0], W[chain + m - 1, 1]
    if c1 != 0.0:
        r = -c0 / c1
        if 0.0 < r < 1.0:
            W[cur, 0] = r
            n = 1
    for lev in range(m - 2, -1, -1):
        nxt = _RB if cur == _RA else _RA
        row, dg = chain + lev, m - lev
        nn = 0
        a, pa = 0.0, W[row, 0]
        for i in range(n + 1):
            b = W[cur, i] if i < n else 1.0
            pb = _horner(W, row, dg, b)
            if pa * pb < 0.0:
                W[nxt, nn] = _bracketed_root(W, row, dg, a, b, pa)
                nn += 1
            elif pb == 0.0 and i < n:
                W[nxt, nn] = b
                nn += 1
            a, pa = b, pb
        cur, n = nxt, nn
    for i in range(n):
        W[out, i] = W[cur, i]
    return n


@njit(**_KW)
def _inside(k, x, pk):
    """Whether ``A_k x <= b_k`` row by row (``x`` a ``(d,)`` point)."""
    d = x.shape[0]
    for h in range(pk.n_halfspaces[k]):
        s = 0.0
        for c in range(d):
            s += pk.A[k, h, c] * x[c]
        if s > pk.b[k, h]:
            return False
    return True


@njit(**_KW)
def _barycentric(k, f, x, pk):
    """The barycentric weights ``(λ0, λ1, λ2)`` of the foot of ``x`` on face ``f``."""
    d = x.shape[0]
    i0, i1, i2 = pk.faces[k, f, 0], pk.faces[k, f, 1], pk.faces[k, f, 2]
    d00 = d01 = d11 = d20 = d21 = 0.0
    for c in range(d):
        v0 = pk.vertices[k, i0, c]
        e0 = pk.vertices[k, i1, c] - v0
        e1 = pk.vertices[k, i2, c] - v0
        w = x[c] - v0
        d00 += e0 * e0
        d01 += e0 * e1
        d11 += e1 * e1
        d20 += w * e0
        d21 += w * e1
    den = d00 * d11 - d01 * d01
    l1 = (d11 * d20 - d01 * d21) / den
    l2 = (d00 * d21 - d01 * d20) / den
    return 1.0 - l1 - l2, l1, l2


@njit(**_KW)
def _closest(k, x, pk, out_p):
    """``(δ², code, index)`` and ``out_p = p*`` for shape ``k`` and a ``(d,)`` point ``x``:
    faces, then edges, then vertices, a later one winning only when strictly nearer."""
    d = x.shape[0]
    if _inside(k, x, pk):
        for c in range(d):
            out_p[c] = x[c]
        return 0.0, _INSIDE, -1
    best, code, idx = math.inf, _VERTEX, 0
    for f in range(pk.n_faces[k]):
        l0, l1, l2 = _barycentric(k, f, x, pk)
        if l0 >= -FEATURE_TOL and l1 >= -FEATURE_TOL and l2 >= -FEATURE_TOL:
            i0 = pk.faces[k, f, 0]
            s = 0.0
            for c in range(d):
                s += (x[c] - pk.vertices[k, i0, c]) * pk.normals[k, f, c]
            if s * s < best:
                best, code, idx = s * s, _FACE, f
    for e in range(pk.n_edges[k]):
        ia, ib = pk.edges[k, e, 0], pk.edges[k, e, 1]
        num = den = 0.0
        for c in range(d):
            ec = pk.vertices[k, ib, c] - pk.vertices[k, ia, c]
            num += (x[c] - pk.vertices[k, ia, c]) * ec
            den += ec * ec
        t = num / den
        if -FEATURE_TOL <= t <= 1.0 + FEATURE_TOL:
            d2 = 0.0
            for c in range(d):
                a = pk.vertices[k, ia, c]
                dc = x[c] - (a + t * (pk.vertices[k, ib, c] - a))
                d2 += dc * dc
            if d2 < best:
                best, code, idx = d2, _EDGE, e
    for v in range(pk.n_vertices[k]):
        d2 = 0.0
        for c in range(d):
            dc = x[c] - pk.vertices[k, v, c]
            d2 += dc * dc
        if d2 < best:
            best, code, idx = d2, _VERTEX, v
    if code == _FACE:
        i0 = pk.faces[k, idx, 0]
        s = 0.0
        for c in range(d):
            s += (x[c] - pk.vertices[k, i0, c]) * pk.normals[k, idx, c]
        for c in range(d):
            out_p[c] = x[c] - s * pk.normals[k, idx, c]
    elif code == _EDGE:
        ia, ib = pk.edges[k, idx, 0], pk.edges[k, idx, 1]
        num = den = 0.0
        for c in range(d):
            ec = pk.vertices[k, ib, c] - pk.vertices[k, ia, c]
            num += (x[c] - pk.vertices[k, ia, c]) * ec
            den += ec * ec
        t = num / den
        for c in range(d):
            a = pk.vertices[k, ia, c]
            out_p[c] = a + t * (pk.vertices[k, ib, c] - a)
    else:
        for c in range(d):
            out_p[c] = pk.vertices[k, idx, c]
    return best, code, idx


@njit(**_KW)
def shape_closest(k, x, pk, out_p):
    """``δ²`` (m²) from a ``(d,)`` point ``x`` (local coordinates) to shape ``k`` of the
    pack ``pk``; ``out_p (d,)`` receives the closest point ``p*`` (``x`` inside)."""
    return _closest(k, x, pk, out_p)[0]


@njit(**_KW)
def shape_feature(k, x, pk, out_p, out_dir):
    """``(δ², code)`` for shape ``k`` at a ``(d,)`` point ``x``: ``out_p`` receives ``p*``,
    ``out_dir (d,)`` the edge's unit direction (code 2), the face's unit normal (code 3)
    or zero (inside 0, vertex 1), which give ``∂²(δ²)/∂x²`` (model.shapes.FEATURE_CODES)."""
    d = x.shape[0]
    d2, code, idx = _closest(k, x, pk, out_p)
    for c in range(d):
        out_dir[c] = 0.0
    if code == _EDGE:
        ia, ib = pk.edges[k, idx, 0], pk.edges[k, idx, 1]
        norm = 0.0
        for c in range(d):
            ec = pk.vertices[k, ib, c] - pk.vertices[k, ia, c]
            out_dir[c] = ec
            norm += ec * ec
        norm = math.sqrt(norm)
        for c in range(d):
            out_dir[c] /= norm
    elif code == _FACE:
        for c in range(d):
            out_dir[c] = pk.normals[k, idx, c]
    return d2, code


@njit(**_KW)
def _square_into_f(W, rows, q):
    """``W[_F] = Σ_{r < rows} W[_P + r](u)²`` (degree 2q), from the vector polynomial."""
    for j in range(2 * q + 1):
        W[_F, j] = 0.0
    for r in range(rows):
        for i in range(q + 1):
            a = W[_P + r, i]
            for j in range(q + 1):
                W[_F, i + j] += a * W[_P + r, j]


@njit(**_KW)
def _bernstein_lower(W, row, deg):
    """A lower bound of ``Σ_k W[row, k] u^k`` on ``[0, 1]``: its least Bernstein
    coefficient, ``b_i = Σ_{j <= i} C(i, j) / C(deg, j) a_j`` (the curve lies in their
    convex hull)."""
    low = math.inf
    for i in range(deg + 1):
        bi, ratio = 0.0, 1.0
        for j in range(i + 1):
            bi += ratio * W[row, j]
            ratio *= (i - j) / (deg - j) if j < deg else 0.0
        low = min(low, bi)
    return low


@njit(**_KW)
def _feature_min(W, q, n_g, chain, best_u, best):
    """Lower ``(best_u, best)`` to the minimum of ``f = W[_F]`` (degree 2q) over ``{u ∈
    [0, 1] : g_i(u) >= -FEATURE_TOL}``, the ``g_i`` in ``W[_G0 + i]`` (degree q).

    A feature whose ``f`` cannot go below ``best`` anywhere on ``[0, 1]`` (its Bernstein
    bound) is skipped before any root is sought: it could not win (ties keep the earlier
    feature), so the result is that of the full search.
    """
    if _bernstein_lower(W, _F, 2 * q) >= best:
        return best_u, best
    nc = 1
    W[_CUT, 0] = 0.0
    for i in range(n_g):
        m = _roots01(W, _G0 + i, q, chain, _OUT)
        for j in range(m):
            W[_CUT, nc] = W[_OUT, j]
            nc += 1
    W[_CUT, nc] = 1.0
    nc += 1
    for i in range(1, nc):  # insertion sort: a few cuts
        v = W[_CUT, i]
        j = i - 1
        while j >= 0 and W[_CUT, j] > v:
            W[_CUT, j + 1] = W[_CUT, j]
            j -= 1
        W[_CUT, j + 1] = v
    deg = 2 * q
    for j in range(deg):
        W[_DF, j] = (j + 1) * W[_F, j + 1]
    ncrit = _roots01(W, _DF, deg - 1, chain, _CRIT) if deg > 0 else 0
    for s in range(nc - 1):
        lo, hi = W[_CUT, s], W[_CUT, s + 1]
        if not hi > lo:
            continue
        mid = 0.5 * (lo + hi)
        ok = True
        for i in range(n_g):
            if _horner(W, _G0 + i, q, mid) < -FEATURE_TOL:
                ok = False
                break
        if not ok:
            continue
        v = _horner(W, _F, deg, lo)
        if v < best:
            best_u, best = lo, v
        v = _horner(W, _F, deg, hi)
        if v < best:
            best_u, best = hi, v
        for j in range(ncrit):
            u = W[_CRIT, j]
            if lo <= u <= hi:
                v = _horner(W, _F, deg, u)
                if v < best:
                    best_u, best = u, v
    return best_u, best


@njit(**_KW)
def shape_step_min(k, R, q, pk, W):
    """``(u, δ²)``: the exact minimum over ``u ∈ [0, 1]`` of ``δ(r(u))²`` (m²) for shape
    ``k`` and the curve ``r(u) = Σ_{c <= q} R[c] u^c`` (``R (>= q + 1, d)``, local
    coordinates, m), as :meth:`Shape.step_min <formsim.model.shapes.Shape.step_min>`.

    ``W`` is a workspace from :func:`step_scratch` for this ``q`` and ``d`` (or larger);
    a smaller one raises ``ValueError``.
    """
    d = R.shape[1]
    if W.shape[0] < _P + d + 2 * q + 1 or W.shape[1] < 3 * q + 3:
        raise ValueError("shape_step_min: the workspace is too small; size it with step_scratch")
    chain = _P + d
    if _inside(k, R[0], pk):
        return 0.0, 0.0
    # The true δ² at the ends bounds the minimum from above, so that _feature_min can
    # skip the features that cannot beat it from the start.
    best_u, best = 0.0, _closest(k, R[0], pk, W[_RB, :d])[0]
    for c in range(d):
        s = 0.0
        for j in range(q, -1, -1):
            s += R[j, c]
        W[_RA, c] = s
    end = _closest(k, W[_RA, :d], pk, W[_RB, :d])[0]
    if end < best:
        best_u, best = 1.0, end
    for f in range(pk.n_faces[k]):
        i0, i1, i2 = pk.faces[k, f, 0], pk.faces[k, f, 1], pk.faces[k, f, 2]
        d00 = d01 = d11 = 0.0
        for c in range(d):
            v0 = pk.vertices[k, i0, c]
            e0 = pk.vertices[k, i1, c] - v0
            e1 = pk.vertices[k, i2, c] - v0
            d00 += e0 * e0
            d01 += e0 * e1
            d11 += e1 * e1
        den = d00 * d11 - d01 * d01
        for j in range(q + 1):
            s = d20 = d21 = 0.0
            for c in range(d):
                v0 = pk.vertices[k, i0, c]
                w = R[j, c] - (v0 if j == 0 else 0.0)
                s += w * pk.normals[k, f, c]
                d20 += w * (pk.vertices[k, i1, c] - v0)
                d21 += w * (pk.vertices[k, i2, c] - v0)
            l1 = (d11 * d20 - d01 * d21) / den
            l2 = (d00 * d21 - d01 * d20) / den
            W[_P, j] = s
            W[_G0, j] = (1.0 if j == 0 else 0.0) - l1 - l2
            W[_G0 + 1, j] = l1
            W[_G0 + 2, j] = l2
        _square_into_f(W, 1, q)
        best_u, best = _feature_min(W, q, 3, chain, best_u, best)
    for e in range(pk.n_edges[k]):
        ia, ib = pk.edges[k, e, 0], pk.edges[k, e, 1]
        ee = 0.0
        for c in range(d):
            ec = pk.vertices[k, ib, c] - pk.vertices[k, ia, c]
            ee += ec * ec
        for j in range(q + 1):
            num = 0.0
            for c in range(d):
                a = pk.vertices[k, ia, c]
                num += (R[j, c] - (a if j == 0 else 0.0)) * (pk.vertices[k, ib, c] - a)
            t = num / ee
            W[_G0, j] = t
            W[_G0 + 1, j] = (1.0 if j == 0 else 0.0) - t
            for c in range(d):
                a = pk.vertices[k, ia, c]
                w = R[j, c] - (a if j == 0 else 0.0)
                W[_P + c, j] = w - t * (pk.vertices[k, ib, c] - a)
        _square_into_f(W, d, q)
        best_u, best = _feature_min(W, q, 2, chain, best_u, best)
    for v in range(pk.n_vertices[k]):
        for j in range(q + 1):
            for c in range(d):
                W[_P + c, j] = R[j, c] - (pk.vertices[k, v, c] if j == 0 else 0.0)
        _square_into_f(W, d, q)
        best_u, best = _feature_min(W, q, 0, chain, best_u, best)
    return best_u, max(best, 0.0)


# Every cached kernel above is keyed on all the compiled sources (backends._cache).
stamp(globals())

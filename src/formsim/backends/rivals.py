"""Compiled (numba) rival laws: linear consensus and Olfati-Saber, with the energy ``V``.

The dense engine (:mod:`formsim.backends.dense`) runs these when its parameters carry
the law code (:data:`~formsim.backends._shared.LAW_CODES`) of a rival: its own prologue
(``v_ref(t)``) and :func:`_rival_prologue` once per right-hand side, then
:func:`_rival_block` for agents
``i0 <= i < i1`` (all of them, or a thread's chunk: each agent's sums run in one order,
so a chunked evaluation is bit-identical to the serial one). The numpy twins are
:class:`formsim.protocols.linear_consensus.LinearConsensusTerm` (with the paper's
obstacle and reference terms) and :class:`formsim.protocols.olfati_saber.OlfatiSaberTerm`;
``tests/test_backend_rivals.py`` pins the two together.

Each law is one scalar ``@njit`` function, twin of the numpy function of the same name:
the σ-norm (:func:`_sigma_norm`, eq. 8 of Olfati-Saber 2006), the bump ``ρ_h``
(:func:`_bump`, eq. 10), ``σ_1`` and the action function ``φ`` (:func:`_sigma1`,
:func:`_phi`, eq. 15), ``φ_α`` (:func:`_phi_alpha`, eq. 16) and ``φ_β`` (:func:`_phi_beta`,
eq. 56), the γ-agent's displacement (:func:`_ref_displacement`, the reference schedule's
integral), and for ``V`` (docs/equations.md §9, eq. 17 of Wang & Li 2020) the kernel
value (:func:`_kernel_value`, eq. 9) and the obstacle potential (:func:`_obstacle_potential`,
eq. 13).

Summation order
---------------
For every agent ``i`` the sums over ``j`` (and over obstacles) run in index order, each
vector component on its own, and the terms are combined as the numpy twins write them:
linear consensus ``(u^c + u^o) + u^r`` with ``u^c = -(k_p Σ_j L_ij (x_j - p_j) +
k_v Σ_j L_ij v_j)`` over every ``j`` (zeros of ``L`` included, as ``einsum`` does);
Olfati-Saber ``(((c1α G_α + c2α V_α) + (c1β G_β + c2β V_β)) - c1γ σ_ε-term) - c2γ (v - p_r)``.
Products with a zero weight (pairs beyond the range, obstacles outside ``d_β``, the
diagonal) are still added, as the numpy ``where``-then-``einsum`` does, so that a
non-finite state gives a non-finite input on both paths. numpy's ``einsum`` and pairwise
sums have their own order: the two agree to rounding (about 1e-16 relative), not bit
for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._cache import stamp
from ._shared import _HOT, LAW_OLFATI_SABER, WS_FO, WS_LR, WS_U, WS_VR, WS_W, _obstacle_ds2
from .shapes import params_pack, shape_closest

__all__ = ["lyapunov", "OS_CONSTANTS"]

#: The Olfati-Saber constants in ``CompiledParams.os_k``, in this order: ``ε`` of the
#: σ-norm, ``a``, ``b`` and the shift ``c = |a - b| / sqrt(4ab)`` of ``φ``, the bump
#: widths ``h_α``, ``h_β``, the σ-norms ``r_α``, ``d_α``, ``d_β`` of range, lattice
#: spacing and obstacle spacing, and the gains ``c1α, c1β, c1γ, c2α, c2β, c2γ``.
OS_CONSTANTS = (
    "eps",
    "a",
    "b",
    "c",
    "h_alpha",
    "h_beta",
    "r_alpha",
    "d_alpha",
    "d_beta",
    "c1_alpha",
    "c1_beta",
    "c1_gamma",
    "c2_alpha",
    "c2_beta",
    "c2_gamma",
)
(K_EPS, K_A, K_B, K_C, K_HA, K_HB, K_RA, K_DA, K_DB) = range(9)
(K_C1A, K_C1B, K_C1G, K_C2A, K_C2B, K_C2G) = range(9, 15)


# ----------------------------------------------------------------------------------
# scalar laws (twins of formsim.protocols.olfati_saber and formsim.model.potentials)
# ----------------------------------------------------------------------------------


@njit(**_HOT)
def _sigma_norm(zz, eps):
    """``‖z‖_σ = (sqrt(1 + ε‖z‖²) − 1)/ε`` (eq. 8) from ``zz = ‖z‖²`` (m²)."""
    return (np.sqrt(1.0 + eps * zz) - 1.0) / eps


@njit(**_HOT)
def _bump(z, h):
    """``ρ_h(z)``: 1 on [0, h), a cosine ramp to 0 on [h, 1], 0 beyond and below 0 (eq. 10).

    NaN gives 0, as :func:`formsim.protocols.olfati_saber.bump` (its ``where`` and mask).
    """
    if z < h:
        r = 1.0
    elif z <= 1.0:
        r = 0.5 * (1.0 + math.cos(np.pi * (z - h) / (1.0 - h)))
    else:
        r = 0.0
    return r * (1.0 if z >= 0 else 0.0)


@njit(**_HOT)
def _sigma1(z):
    """``σ_1(z) = z / sqrt(1 + z²)``."""
    return z / np.sqrt(1.0 + z * z)


@njit(**_HOT)
def _phi(z, a, b, c):
    """``φ(z) = ½[(a+b) σ1(z+c) + (a−b)]`` (eq. 15), ``c = |a−b|/sqrt(4ab)`` given."""
    return 0.5 * ((a + b) * _sigma1(z + c) + (a - b))


@njit(**_HOT)
def _phi_alpha(z, k):
    """``φ_α(z) = ρ_hα(z/r_α) φ(z − d_α)`` (eq. 16), constants ``k`` (:data:`OS_CONSTANTS`)."""
    return _bump(z / k[K_RA], k[K_HA]) * _phi(z - k[K_DA], k[K_A], k[K_B], k[K_C])


@njit(**_HOT)
def _phi_beta(z, k):
    """``φ_β(z) = ρ_hβ(z/d_β)(σ1(z − d_β) − 1)`` (eq. 56)."""
    return _bump(z / k[K_DB], k[K_HB]) * (_sigma1(z - k[K_DB]) - 1.0)


@njit(**_HOT)
def _ref_displacement(t, tk, vk, cum, slope, k):
    """Component ``k`` of ``∫_0^t v_ref`` for a schedule, from the tables of
    :meth:`~formsim.protocols.paper.ReferenceVelocityTerm.displacement_knots` (m)."""
    nk = tk.size
    j = 0  # np.searchsorted(tk, t, side="right"): the knots at or before t
    while j < nk and tk[j] <= t:
        j += 1
    q = min(max(j - 1, 0), nk - 1)
    if t < tk[0]:
        return t * vk[0, k]
    tau = t - tk[q]
    return cum[q, k] + vk[q, k] * tau + 0.5 * slope[q, k] * (tau * tau)


@njit(**_HOT)
def _kernel_value(kernel, s, h):
    """``φ(s, h)`` of the kernel with code ``kernel`` (``KERNEL_CODES``), eq. (9).

    Code 0: ``ln(s/h²) + h²/s − 1``; code 1: ``ln(r/h) + h/r − 1``, ``r = sqrt(s)``.
    """
    if kernel == 0:
        h2 = h * h
        return np.log(s / h2) + h2 / s - 1.0
    r = np.sqrt(s)
    return np.log(r / h) + h / r - 1.0


@njit(**_HOT)
def _obstacle_potential(gamma, r2, big_r2, q):
    """``U = γ((R² − r²)/(δ² − r²) − 1)²`` for ``r² < q = δ² <= R²``, 0 beyond, inf
    inside (eq. 13). ``r2 = r²``, ``big_r2 = R²`` (m²)."""
    if q > big_r2:
        return 0.0
    if q > r2:
        w = (big_r2 - r2) / (q - r2) - 1.0
        return gamma * (w * w)
    return np.inf  # a collision, or NaN (as the numpy where)


# ----------------------------------------------------------------------------------
# right-hand side
# ----------------------------------------------------------------------------------


@njit(**_HOT)
def _leader(t, p, Vr, Lr):
    """The γ-agent (``GammaAgent``): ``q_r(t)`` into ``Lr[0]``, ``p_r(t)`` into ``Lr[1]``.

    Without a reference it moves with ``os_vel[0]``; with one, with ``v_ref(t)``, which
    the dense engine's prologue has put in ``Vr[0]``.
    """
    for k in range(p.d):
        if p.os_vel.shape[0] > 0:  # no reference: the mean initial velocity
            Lr[0, k] = p.os_start[k] + t * p.os_vel[0, k]
            Lr[1, k] = p.os_vel[0, k]
        elif p.os_tk.size == 0:  # a constant v_ref
            Lr[0, k] = p.os_start[k] + t * Vr[0, k]
            Lr[1, k] = Vr[0, k]
        else:
            disp = _ref_displacement(t, p.os_tk, p.os_vk, p.os_cum, p.os_slope, k)
            Lr[0, k] = p.os_start[k] + disp
            Lr[1, k] = Vr[0, k]


@njit(**_HOT)
def _rival_prologue(t, p, ws):
    """What every agent of a rival law reads besides ``v_ref(t)``: the γ-agent."""
    if p.law == LAW_OLFATI_SABER:
        _leader(t, p, ws[WS_VR], ws[WS_LR])


@njit(**_HOT)
def _obstacle_sum(i, y, p, Fo):
    """``Fo[i] = Σ_k 2 ∂U/∂q (x_i − O_k)`` over obstacles with ``q <= R²`` (eqs. 13-15);
    the paper's obstacle term is ``-Fo[i]``."""
    d = p.d
    C, r2, R2, oc = p.centers, p.obs_r2, p.obs_R2, p.obs_c
    xi = i * d
    for k in range(d):
        Fo[i, k] = 0.0
    for o in range(C.shape[0]):
        if p.sh_of.size > 0 and p.sh_of[o] >= 0:  # a shape: from its core's closest point
            x, rel = p.sh_pt[i], p.sh_rel[i]
            for k in range(d):
                x[k] = y[xi + k] - C[o, k]
            shape_closest(p.sh_of[o], x, params_pack(p), rel)
            qd = 0.0
            for k in range(d):
                rel[k] = x[k] - rel[k]
                qd += rel[k] * rel[k]
            if not (qd > R2[o]):
                coef = _obstacle_ds2(oc[o], r2[o], R2[o], qd)
                for k in range(d):
                    Fo[i, k] += coef * rel[k]
            continue
        qd = 0.0
        for k in range(d):
            t = y[xi + k] - C[o, k]
            qd += t * t
        if not (qd > R2[o]):
            coef = _obstacle_ds2(oc[o], r2[o], R2[o], qd)
            for k in range(d):
                Fo[i, k] += coef * (y[xi + k] - C[o, k])


@njit(**_HOT)
def _linear_block(i0, i1, y, p, ws, out):
    """Linear consensus (Ren & Beard 2008) + the paper's obstacle and reference terms.

    ``U[i] = u_i^c = -Σ_j L_ij [k_p (x_j − p_j) + k_v v_j]`` (the Laplacian form of
    ``-Σ_j a_ij [k_p ((x_i − x_j) − (p_i − p_j)) + k_v (v_i − v_j)]``), ``Fo`` the
    obstacle sums, ``Vr`` = ``v_ref(t)``.
    """
    n, d = p.n, p.d
    nd = n * d
    L, P, kp, kv = p.lc_L, p.lc_offsets, p.lc_kp, p.lc_kv
    U, Fo, Vr = ws[WS_U], ws[WS_FO], ws[WS_VR]
    mgain = -p.ref_gain
    for i in range(i0, i1):
        xi = i * d
        vi = nd + i * d
        for k in range(d):
            ax = 0.0
            av = 0.0
            for j in range(n):
                lij = L[i, j]
                ax += lij * (y[j * d + k] - P[j, k])
                av += lij * y[nd + j * d + k]
            U[i, k] = -(kp * ax + kv * av)
        _obstacle_sum(i, y, p, Fo)
        ref = p.ref_mask[i]
        for k in range(d):
            u = U[i, k] + (-Fo[i, k])
            if ref:
                u = u + mgain * (y[vi + k] - Vr[0, k])
            out[vi + k] = u
            out[xi + k] = y[vi + k]


@njit(**_HOT)
def _olfati_saber_block(i0, i1, y, p, ws, out):
    """Olfati-Saber's Algorithm 3: α-, β- and γ-terms (eqs. 8-16, 56-63) into ``U[i]``.

    ``W[i]`` holds the sums ``G_α, V_α, G_β, V_β`` (``d`` columns each): the gradient
    and velocity-matching sums over agents and over β-agents (obstacle projections).
    """
    n, d = p.n, p.d
    nd = n * d
    k = p.os_k
    eps, ra, ha, da = k[K_EPS], k[K_RA], k[K_HA], k[K_DA]
    db, hb = k[K_DB], k[K_HB]
    a, b, c = k[K_A], k[K_B], k[K_C]
    C, R = p.centers, p.radius
    nobs = C.shape[0]
    U, W, Lr = ws[WS_U], ws[WS_W], ws[WS_LR]
    for i in range(i0, i1):
        xi = i * d
        vi = nd + i * d
        for q in range(4 * d):
            W[i, q] = 0.0
        # α: Σ_j φ_α(‖q_j − q_i‖_σ) σ_ε(q_j − q_i) and Σ_j a_ij (p_j − p_i), a_ij = ρ_h(z/r_α)
        for j in range(n):
            zz = 0.0
            for m in range(d):
                e = y[j * d + m] - y[xi + m]
                zz += e * e
            zs = _sigma_norm(zz, eps)
            if j == i:
                wg = 0.0
                wv = 0.0
            else:
                wv = _bump(zs / ra, ha)
                wg = wv * _phi(zs - da, a, b, c)
            den = np.sqrt(1.0 + eps * zz)
            for m in range(d):
                W[i, m] += wg * ((y[j * d + m] - y[xi + m]) / den)
                W[i, d + m] += wv * (y[nd + j * d + m] - y[vi + m])
        # β: the projection q̂ of agent i on each sphere, with velocity μ P v_i
        for o in range(nobs):
            dd = 0.0
            for m in range(d):
                e = y[xi + m] - C[o, m]
                dd += e * e
            dist = np.sqrt(dd)
            mu = R[o] / dist
            uv = 0.0
            for m in range(d):
                uv += ((y[xi + m] - C[o, m]) / dist) * y[vi + m]
            zz = 0.0
            for m in range(d):
                e = (C[o, m] + mu * (y[xi + m] - C[o, m])) - y[xi + m]
                zz += e * e
            zs = _sigma_norm(zz, eps)
            if zs < db:
                wg = _phi_beta(zs, k)
                wv = _bump(zs / db, hb)
            else:
                wg = 0.0
                wv = 0.0
            den = np.sqrt(1.0 + eps * zz)
            for m in range(d):
                rel = y[xi + m] - C[o, m]
                e = (C[o, m] + mu * rel) - y[xi + m]
                W[i, 2 * d + m] += wg * (e / den)
                vm = y[vi + m]
                W[i, 3 * d + m] += wv * (mu * (vm - uv * (rel / dist)) - vm)
        # γ: −c1γ σ_1(q_i − q_r) − c2γ (p_i − p_r)
        gg = 0.0
        for m in range(d):
            e = y[xi + m] - Lr[0, m]
            gg += e * e
        gden = np.sqrt(1.0 + gg)
        for m in range(d):
            u = k[K_C1A] * W[i, m]
            u = u + k[K_C2A] * W[i, d + m]
            if nobs > 0:
                u = u + (k[K_C1B] * W[i, 2 * d + m] + k[K_C2B] * W[i, 3 * d + m])
            u = u - k[K_C1G] * (y[xi + m] - Lr[0, m]) / gden
            u = u - k[K_C2G] * (y[vi + m] - Lr[1, m])
            U[i, m] = u
            out[vi + m] = u
            out[xi + m] = y[vi + m]


@njit(**_HOT)
def _rival_block(i0, i1, y, p, ws, out):
    """``out`` for agents ``i0 <= i < i1`` under the rival law ``p.law``."""
    if p.law == LAW_OLFATI_SABER:
        _olfati_saber_block(i0, i1, y, p, ws, out)
    else:
        _linear_block(i0, i1, y, p, ws, out)


# ----------------------------------------------------------------------------------
# the energy V
# ----------------------------------------------------------------------------------


@njit(**_HOT)
def _lyapunov(y, p):
    """``V`` of eq. (17) at the flat state ``y``: every protocol's energy (J/kg).

    ``½ Σ_i ‖v_i‖² + ½ Σ_i Σ_{j≠i} a w_ij φ(s_ij, h_ij) + Σ_i Σ_k U_k(x_i)``, the twin of
    :meth:`formsim.protocols.paper.PaperProtocol.lyapunov` (pairs with ``w_ij = 0`` left
    out, as there).
    """
    n, d = p.n, p.d
    nd = n * d
    kin = 0.0
    for q in range(nd):
        kin += y[nd + q] * y[nd + q]
    form = 0.0
    for i in range(n):
        for j in range(n):
            w = p.weights[i, j]
            if j == i or w == 0.0:
                continue
            s = 0.0
            for m in range(d):
                e = y[i * d + m] - y[j * d + m]
                s += e * e
            form += (p.a * w) * _kernel_value(p.kernel, s, p.h[i, j])
    obs = 0.0
    for i in range(n):
        for o in range(p.centers.shape[0]):
            q = 0.0
            for m in range(d):
                e = y[i * d + m] - p.centers[o, m]
                q += e * e
            obs += _obstacle_potential(p.gamma, p.obs_r2[o], p.obs_R2[o], q)
    return (0.5 * kin + 0.5 * form) + obs


@njit(**_HOT)
def _lyapunov_samples(Y, p, out):
    for s in range(Y.shape[0]):
        out[s] = _lyapunov(Y[s], p)


def lyapunov(Y, p) -> np.ndarray:
    """``V`` (eq. 17) of each flat state ``Y`` ``(..., 2 n d)``, shape ``(...)``.

    Equals ``protocol.lyapunov(x, v)`` of every protocol the dense engine runs (to
    rounding: the sums run in index order).
    """
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    flat = Y.reshape(-1, Y.shape[-1])
    out = np.empty(flat.shape[0])
    _lyapunov_samples(flat, p, out)
    return out.reshape(Y.shape[:-1])


# Every cached kernel above is keyed on all the compiled sources (backends._cache).
stamp(globals())

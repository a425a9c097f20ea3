"""JAX twins of the rival laws, linear consensus and Olfati-Saber (issue 18).

Each is the total input of ``build_protocol(scenario).control(x, v, t)`` for that
protocol, without saturation or the CBF filter, on still ball obstacles:

* ``"linear-consensus"``: Ren & Beard's displacement consensus
  (:class:`~formsim.protocols.linear_consensus.LinearConsensusTerm`) plus the paper's
  obstacle term (Wang & Li 2020, eqs. 13-15) and, where the scenario has one, its
  reference term, summed in that order as the numpy ``SumProtocol`` does;
* ``"olfati-saber"``: Algorithm 3 of Olfati-Saber 2006
  (:class:`~formsim.protocols.olfati_saber.OlfatiSaberTerm`): α-, β- and γ-terms, the
  γ-agent moving with the reference schedule (or the mean initial velocity).

Like :func:`formsim.backends.jax_engine._terms`, :func:`rival_input` takes ``s`` (fixed
arrays, :func:`rival_arrays`), ``p`` (what may be differentiated, keyed by scenario key,
:func:`rival_params`), ``t`` and one state ``x``, ``v`` of shape ``(n, d)``; it uses
jax.numpy only, so ``jit``, ``vmap`` and ``grad`` apply. Its arithmetic follows the
numpy twins expression by expression (zero weights multiplied in, not skipped, as the
numpy ``where``-then-``einsum``); the two agree to rounding, not bit for bit (einsum
orders differ). tests/test_jax_rivals.py pins them together and the gradients to central
differences of the numpy laws.

What is held fixed: the formation offsets (the Procrustes fit to the initial positions),
the γ-agent's start (the initial centroid) and, without a reference, its velocity (the
mean initial velocity), and every Olfati-Saber constant but the gains: a differentiated
``agents.positions`` or ``agents.velocities`` does not move them (in numpy a changed
start would). The obstacle centres may be differentiated (``p["obstacles.centers"]``).
"""

from __future__ import annotations

import numpy as np

from ..errors import FormsimError

__all__ = ["RIVALS", "rival_arrays", "rival_params", "rival_input"]

#: The protocol names :func:`rival_input` computes.
RIVALS = ("linear-consensus", "olfati-saber")

_LC = "protocol.linear-consensus."
_OS = "protocol.olfati-saber."
_C1 = ("c1_alpha", "c1_beta", "c1_gamma")
_C2 = ("c2_alpha", "c2_beta", "c2_gamma")


# ----------------------------------------------------------------------------------
# the scenario as arrays
# ----------------------------------------------------------------------------------


def rival_arrays(scenario) -> dict:
    """The fixed arrays and constants of both rival laws for ``scenario``.

    Parameters
    ----------
    scenario : Scenario
        Any scenario; only its still ball obstacles are read (centres, radii), shapes
        and motion are not (the jax engine refuses those worlds).

    Returns
    -------
    dict
        numpy arrays and floats:

        ``adjacency``, ``laplacian`` ``(n, n)``
            ``a_ij`` and ``L = diag(Σ_j a_ij) - A``.
        ``offsets`` ``(n, d)``
            The formation offsets ``p`` of linear consensus (``_aligned_offsets``).
        ``centers`` ``(m, d)``, ``radius``, ``detection`` ``(m,)``
            Obstacle centres ``O_k``, radii ``r_k`` and detection radii ``R_k`` (m); a
            ``p["obstacles.centers"]`` takes the place of ``centers``.
        ``os_eps``, ``os_a``, ``os_b``, ``os_c``, ``os_h_alpha``, ``os_h_beta``
            Olfati-Saber's ``ε``, ``a``, ``b``, ``c = |a - b| / sqrt(4ab)`` and the bump
            widths ``h_α``, ``h_β``.
        ``os_d_alpha``, ``os_r_alpha``, ``os_d_beta``
            The σ-norms of the lattice spacing ``d``, the range ``r`` and the obstacle
            spacing ``d'`` (eq. 8).
        ``os_start`` ``(d,)``, and ``os_velocity`` ``(d,)`` without a reference
            The γ-agent's start and constant velocity.
        ``ref_mask`` ``(n,)``, ``ref_velocity`` ``(d,)`` or ``(K, d)``, ``ref_times``
        ``(K,)`` (a schedule only)
            The reference term's agents (1.0 or 0.0) and ``v_ref``.
        ``ref_tk``, ``ref_vk``, ``ref_cum``, ``ref_slope`` (a schedule only)
            :meth:`~formsim.protocols.paper.ReferenceVelocityTerm.displacement_knots`,
            for the γ-agent's position ``∫_0^t v_ref``.
    """
    from ..protocols.build import aligned_offsets, build_paper_protocol, olfati_saber_term

    paper = build_paper_protocol(scenario)
    adj = np.asarray(scenario.graph.adjacency, dtype=float)
    field = paper.obstacle.field
    s = {
        "centers": np.asarray(field.centers, dtype=float).reshape(-1, scenario.dim),
        "adjacency": adj,
        "laplacian": np.diag(adj.sum(axis=1)) - adj,  # as LinearConsensusTerm
        "offsets": np.asarray(aligned_offsets(scenario), dtype=float),
        "radius": np.asarray(field.radius, dtype=float).reshape(-1),
        "detection": np.asarray(field.detection_radius, dtype=float).reshape(-1),
    }
    term = olfati_saber_term(scenario, paper)
    a, b = float(term.a), float(term.b)
    s.update(
        os_eps=float(term.eps),
        os_a=a,
        os_b=b,
        os_c=float(abs(a - b) / np.sqrt(4.0 * a * b)),  # as olfati_saber.phi
        os_h_alpha=float(term.h_alpha),
        os_h_beta=float(term.h_beta),
        os_d_alpha=term.d_alpha,
        os_r_alpha=term.r_alpha,
        os_d_beta=term.d_beta,
        os_start=np.asarray(term.leader.start, dtype=float),
    )
    ref = paper.reference
    if ref is None:
        s["os_velocity"] = np.asarray(term.leader.velocity, dtype=float)
        return s
    s["ref_mask"] = ref.mask.astype(float)
    s["ref_velocity"] = np.asarray(ref.velocity, dtype=float)
    if ref.times is not None:
        s["ref_times"] = np.asarray(ref.times, dtype=float)
        tk, vk, cum, slope = ref.displacement_knots()
        s.update(ref_tk=tk, ref_vk=vk, ref_cum=cum, ref_slope=slope)
    return s


def rival_params(scenario, name: str | None = None) -> dict:
    """The differentiable parameters of the rival law ``name``, keyed by scenario key.

    Parameters
    ----------
    scenario : Scenario
    name : str, optional
        ``"linear-consensus"`` or ``"olfati-saber"``; default the scenario's protocol.

    Returns
    -------
    dict
        ``"linear-consensus"``: ``protocol.linear-consensus.k_p``,
        ``protocol.linear-consensus.k_v``, ``protocol.gamma`` (the paper's obstacle
        gain) and, with a reference, ``reference.gain``.
        ``"olfati-saber"``: ``protocol.olfati-saber.c1_alpha``, ``c1_beta`` and
        ``c1_gamma``, and each of ``c2_alpha``, ``c2_beta``, ``c2_gamma`` that the
        scenario sets (one it leaves out is ``2 sqrt(c1)``, derived in
        :func:`rival_input` as at build time, so that a derivative with respect to
        ``c1`` is that of ``formsim run --set`` on ``c1`` alone).
        Floats. The obstacle centres are not among them: :func:`rival_input` reads
        ``p["obstacles.centers"]`` ``(m, d)`` where given (as
        :class:`~formsim.backends.jax_engine.JaxRun`'s params hold them), else
        ``s["centers"]``.

    Raises
    ------
    FormsimError
        When ``name`` (or the scenario's protocol) is not a rival.
    """
    p = scenario.protocol
    name = p.base if name is None else name
    if name == "linear-consensus":
        out = {
            _LC + "k_p": float(p.option(name, "k_p")),
            _LC + "k_v": float(p.option(name, "k_v")),
            "protocol.gamma": float(p.gamma),
        }
        if scenario.reference is not None:
            out["reference.gain"] = float(scenario.reference.gain)
    elif name == "olfati-saber":
        out = {_OS + k: float(p.option(name, k)) for k in _C1}
        for k in _C2:
            if p.option(name, k) is not None:
                out[_OS + k] = float(p.option(name, k))
    else:
        raise FormsimError("protocol.name", f"{name!r} is not a rival; use one of {RIVALS}")
    return out


# ----------------------------------------------------------------------------------
# the laws
# ----------------------------------------------------------------------------------


def rival_input(name: str, s: dict, p: dict, t, x, v):
    """The total input ``u`` ``(n, d)`` of the rival law ``name`` at ``(t, x, v)``.

    Equals ``build_protocol(scenario).control(x, v, t)`` of the scenario under that
    protocol (without saturation or the CBF filter), to rounding.

    Parameters
    ----------
    name : str
        ``"linear-consensus"`` or ``"olfati-saber"`` (static under ``jit``).
    s : dict
        :func:`rival_arrays`.
    p : dict
        :func:`rival_params` for ``name`` (values may be traced), and optionally
        ``"obstacles.centers"`` ``(m, d)`` in place of ``s["centers"]``.
    t : float
        Time (s), read by the reference term and the γ-agent.
    x, v : array, shape (n, d)
        Positions (m) and velocities (m/s).

    Returns
    -------
    jax.Array, shape (n, d)
    """
    if name == "linear-consensus":
        return _linear_consensus(s, p, t, x, v)
    if name == "olfati-saber":
        return _olfati_saber_input(s, p, t, x, v)
    raise FormsimError("protocol.name", f"{name!r} is not a rival; use one of {RIVALS}")


def _linear_consensus(s, p, t, x, v):
    """``u^c + u^o (+ u^r)``, with ``u_i^c = -Σ_j a_ij [k_p ((x_i - x_j) - (p_i - p_j)) +
    k_v (v_i - v_j)] = -(k_p L (x - p) + k_v L v)_i`` (Ren & Beard 2008, ch. 4)."""
    import jax.numpy as jnp

    lap = s["laplacian"]
    ex = x - s["offsets"]
    u = -(
        p[_LC + "k_p"] * jnp.einsum("ij,jk->ik", lap, ex)
        + p[_LC + "k_v"] * jnp.einsum("ij,jk->ik", lap, v)
    )
    if s["radius"].shape[0]:
        u = u + _paper_obstacle(s, p, x)
    if "ref_mask" in s:
        u = u + _paper_reference(s, p, t, v)
    return u


def _paper_obstacle(s, p, x):
    """``u_i^o = -Σ_k 2 ∂U/∂q (x_i - O_k)``, ``∂U/∂q = -2γ (R² - r²)(R² - q)/(q - r²)³``
    for ``q = ‖x_i - O_k‖² <= R²`` and 0 beyond (Wang & Li 2020, eqs. 13-15; the twin
    of :class:`~formsim.protocols.paper.ObstacleAvoidanceTerm`)."""
    import jax.numpy as jnp

    rel = x[:, None, :] - _centers(s, p)[None]
    q = jnp.einsum("imk,imk->im", rel, rel)
    r, big = s["radius"], s["detection"]
    r2, big2 = r * r, big * big
    # the discarded branch is evaluated at a safe q, so that its gradient stays finite
    outside = q > big2
    safe_q = jnp.where(outside, 0.5 * (r2 + big2), q)
    val = -2.0 * p["protocol.gamma"] * (big2 - r2) * (big2 - safe_q) / (safe_q - r2) ** 3
    coef = 2.0 * jnp.where(outside, 0.0, val)
    return -jnp.einsum("im,imk->ik", coef, rel)


def _centers(s, p):
    """The obstacle centres ``(m, d)``: ``p["obstacles.centers"]`` if given (to be
    differentiated), else the scenario's."""
    return p["obstacles.centers"] if "obstacles.centers" in p else s["centers"]


def _reference_velocity(s, t):
    """``v_ref(t)`` ``(d,)``: constant, or the schedule interpolated per component."""
    import jax.numpy as jnp

    vel = s["ref_velocity"]
    if "ref_times" not in s:
        return vel
    return jnp.stack([jnp.interp(t, s["ref_times"], vel[:, k]) for k in range(vel.shape[1])])


def _paper_reference(s, p, t, v):
    """``u_i^r = -k_r (v_i - v_ref(t))`` on the reference agents (the twin of
    :class:`~formsim.protocols.paper.ReferenceVelocityTerm`)."""
    vref = _reference_velocity(s, t)[None, :]
    return -p["reference.gain"] * (v - vref) * s["ref_mask"][:, None]


def _sigma_norm(z, eps):
    """``‖z‖_σ = (sqrt(1 + ε‖z‖²) − 1)/ε`` over the last axis (eq. 8)."""
    import jax.numpy as jnp

    return (jnp.sqrt(1.0 + eps * (z * z).sum(-1)) - 1.0) / eps


def _sigma_grad(z, eps):
    """``σ_ε(z) = z / sqrt(1 + ε‖z‖²)`` (eq. 9)."""
    import jax.numpy as jnp

    return z / jnp.sqrt(1.0 + eps * (z * z).sum(-1, keepdims=True))


def _bump(z, h):
    """``ρ_h(z)``: 1 on [0, h), a cosine ramp to 0 on [h, 1], 0 beyond and below 0
    (eq. 10). Every branch is finite, so plain ``where`` keeps gradients finite."""
    import jax.numpy as jnp

    ramp = 0.5 * (1.0 + jnp.cos(jnp.pi * (z - h) / (1.0 - h)))
    return jnp.where(z < h, 1.0, jnp.where(z <= 1.0, ramp, 0.0)) * (z >= 0)


def _sigma1(z):
    """``σ_1(z) = z / sqrt(1 + z²)``."""
    import jax.numpy as jnp

    return z / jnp.sqrt(1.0 + z * z)


def _phi_alpha(z, s):
    """``φ_α(z) = ρ_hα(z/r_α) φ(z − d_α)`` (eq. 16), ``φ(z) = ½[(a+b) σ1(z+c) + (a−b)]``
    (eq. 15)."""
    a, b = s["os_a"], s["os_b"]
    phi = 0.5 * ((a + b) * _sigma1(z - s["os_d_alpha"] + s["os_c"]) + (a - b))
    return _bump(z / s["os_r_alpha"], s["os_h_alpha"]) * phi


def _phi_beta(z, s):
    """``φ_β(z) = ρ_hβ(z/d_β)(σ1(z − d_β) − 1)`` (eq. 56)."""
    db = s["os_d_beta"]
    return _bump(z / db, s["os_h_beta"]) * (_sigma1(z - db) - 1.0)


def _os_gains(p):
    """``(c1α, c1β, c1γ)`` and ``(c2α, c2β, c2γ)``; a ``c2`` not in ``p`` is ``2 sqrt(c1)``,
    Olfati-Saber's choice, as ``OlfatiSaberTerm`` derives it."""
    import jax.numpy as jnp

    c1 = tuple(p[_OS + k] for k in _C1)
    c2 = tuple(
        p[_OS + k] if _OS + k in p else 2.0 * jnp.sqrt(g) for k, g in zip(_C2, c1, strict=True)
    )
    return c1, c2


def _leader(s, t):
    """The γ-agent ``(q_r(t), p_r(t))``, each ``(d,)`` (the twin of ``GammaAgent``): the
    start plus ``∫_0^t v_ref`` and ``v_ref(t)``, or the mean initial velocity without a
    reference."""
    import jax.numpy as jnp

    c0 = s["os_start"]
    if "ref_velocity" not in s:
        v0 = s["os_velocity"]
        return c0 + t * v0, v0
    if "ref_times" not in s:
        vel = s["ref_velocity"]
        return c0 + t * vel, vel
    # ReferenceVelocityTerm.reference_displacement, exact for the piecewise-linear v_ref
    tk, vk, cum, slope = (jnp.asarray(s[k]) for k in ("ref_tk", "ref_vk", "ref_cum", "ref_slope"))
    k = jnp.clip(jnp.searchsorted(tk, t, side="right") - 1, 0, tk.shape[0] - 1)
    tau = t - tk[k]
    disp = cum[k] + vk[k] * tau + 0.5 * slope[k] * tau**2
    disp = jnp.where(t < tk[0], t * vk[0], disp)
    return c0 + disp, _reference_velocity(s, t)


def _olfati_saber_input(s, p, t, x, v):
    """Algorithm 3 of Olfati-Saber 2006 (eqs. 8-16, 56-63):

    ``u_i = c1α Σ_j φ_α(‖q_j − q_i‖_σ) σ_ε(q_j − q_i) + c2α Σ_j a_ij (p_j − p_i)
    + (β-terms) − c1γ σ_1(q_i − q_r) − c2γ (p_i − p_r)``, ``a_ij = ρ_hα(‖q_j − q_i‖_σ/r_α)``
    for ``j != i``, combined in the order of ``OlfatiSaberTerm.__call__``."""
    import jax.numpy as jnp

    eps = s["os_eps"]
    (c1a, c1b, c1g), (c2a, c2b, c2g) = _os_gains(p)
    off = ~jnp.eye(x.shape[0], dtype=bool)
    dq = x[None, :, :] - x[:, None, :]  # q_j - q_i at [i, j]
    dp = v[None, :, :] - v[:, None, :]
    zs = _sigma_norm(dq, eps)
    w_grad = jnp.where(off, _phi_alpha(zs, s), 0.0)
    w_vel = jnp.where(off, _bump(zs / s["os_r_alpha"], s["os_h_alpha"]), 0.0)
    u = c1a * jnp.einsum("ij,ijk->ik", w_grad, _sigma_grad(dq, eps))
    u = u + c2a * jnp.einsum("ij,ijk->ik", w_vel, dp)
    if s["radius"].shape[0]:
        u = u + _beta(s, p, x, v, eps, c1b, c2b)
    q_r, p_r = _leader(s, t)
    e = x - q_r[None, :]
    u = u - c1g * e / jnp.sqrt(1.0 + (e * e).sum(-1, keepdims=True))
    return u - c2g * (v - p_r[None, :])


def _beta(s, p, x, v, eps, c1b, c2b):
    """The β-agents' terms (eqs. 56-59): ``q̂_ik = O_k + μ (q_i − O_k)``, ``μ = r_k/‖q_i −
    O_k‖``, the projection of agent i on sphere k, with velocity ``p̂_ik = μ P p_i``
    (``P = I − a aᵀ``, ``a`` the unit normal), acting within ``‖q̂_ik − q_i‖_σ < d_β``:
    ``c1β Σ_k φ_β(z_ik) σ_ε(q̂_ik − q_i) + c2β Σ_k b_ik (p̂_ik − p_i)``, ``b_ik =
    ρ_hβ(z_ik/d_β)``. Singular only at an obstacle's centre, where the numpy twin is NaN
    too."""
    import jax.numpy as jnp

    centers = _centers(s, p)
    rel = x[:, None, :] - centers[None]  # (n, m, d)
    dist = jnp.sqrt((rel * rel).sum(-1, keepdims=True))
    unit = rel / dist
    mu = s["radius"][:, None] / dist
    q_hat = centers[None] + mu * rel
    vv = v[:, None, :]
    p_hat = mu * (vv - (unit * vv).sum(-1, keepdims=True) * unit)
    dq = q_hat - x[:, None, :]
    zs = _sigma_norm(dq, eps)
    db = s["os_d_beta"]
    inside = zs < db
    w_grad = jnp.where(inside, _phi_beta(zs, s), 0.0)
    w_vel = jnp.where(inside, _bump(zs / db, s["os_h_beta"]), 0.0)
    u = c1b * jnp.einsum("im,imk->ik", w_grad, _sigma_grad(dq, eps))
    return u + c2b * jnp.einsum("im,imk->ik", w_vel, p_hat - vv)

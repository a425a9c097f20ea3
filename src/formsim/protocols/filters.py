"""Wrappers applied after a nominal protocol: actuator saturation and a CBF safety filter."""

from __future__ import annotations

import numpy as np

from ..model.obstacles import ObstacleField
from ..model.world import centers_at, velocities_at
from .base import Protocol
from .paper import obstacle_offsets

__all__ = ["saturate", "Saturated", "CBFFilter", "default_d_min"]


def saturate(u: np.ndarray, u_max: float, mode: str = "norm") -> np.ndarray:
    """Clip each agent's input: ``‖u_i‖ <= u_max`` (``"norm"``) or ``|u_ik| <= u_max``."""
    if mode == "component":
        return np.clip(u, -u_max, u_max)
    norm = np.sqrt((u * u).sum(-1, keepdims=True))
    scale = np.minimum(1.0, u_max / np.maximum(norm, np.finfo(float).tiny))
    return u * scale


class Saturated(Protocol):
    """``sat(u_nominal)``: the nominal protocol, then actuator saturation.

    ``control_terms`` reports the nominal (unsaturated) terms; ``control`` the
    saturated input actually applied. Under saturation the obstacle barrier is no
    longer infinite, so collisions become possible; the events catch them.
    """

    def __init__(self, inner: Protocol, u_max: float, mode: str = "norm"):
        self.inner, self.u_max, self.mode = inner, float(u_max), mode
        self.name = inner.name
        self.terms = inner.terms

    def control(self, x, v, t=0.0):
        return saturate(self.inner.control(x, v, t), self.u_max, self.mode)

    def control_terms(self, x, v, t=0.0):
        return self.inner.control_terms(x, v, t)

    def lyapunov(self, x, v):
        return self.inner.lyapunov(x, v)


def default_d_min(collision_distance: float, margin: float) -> float:
    """The CBF's default minimum inter-agent distance: ``collision_distance + margin``.

    A barrier held at ``d_min = collision_distance`` keeps a pair exactly on the agent
    event's threshold, where the event locator must prove ``g > 0`` for ever smaller
    ``g`` (the 5-agent run of ``tests/test_cbf.py`` did not finish in 300 s before the
    scan had a budget). ``margin``, the clearance the filter already keeps from every
    obstacle surface, keeps pairs the same distance off their threshold. A
    ``collision_distance`` of 0 (no agent event) keeps the pair constraints off.
    """
    return collision_distance + margin if collision_distance > 0 else 0.0


class CBFFilter(Protocol):
    """A control-barrier-function safety filter around a nominal protocol.

    For double integrators each barrier ``h`` has relative degree two; the filter
    enforces the exponential CBF condition (Nguyen & Sreenath 2016)

        ḧ + k1 ḣ + k0 h >= 0,

    which is affine in ``u``, for obstacles ``h_ik = ‖x_i − O_k‖² − (r_k + margin)²`` and,
    if ``d_min > 0``, agent pairs ``h_ij = ‖x_i − x_j‖² − d_min²``. Each evaluation
    solves the minimal change ``min ‖u − u_nom‖²`` subject to these constraints
    (and ``u_max``): in closed form when one constraint applies and there is no
    ``u_max``, else as one QP over all agents (qpsolvers with quadprog, an exact
    active-set method, so the closed loop stays a smooth ODE). ``‖u_i‖ <= u_max``
    is imposed as the inscribed 16-gon in 2-D, or the inscribed box in other
    dimensions (``|u_ik| <= u_max`` exactly, for ``mode="component"``).

    If the QP is infeasible (the conditions contradict each other or the bounds),
    the filter applies the least-violating input: the QP again with each condition
    scaled to a unit gradient and softened by a slack ``s`` (m/s²) penalised
    ``1e6 ‖s‖²``, the input bounds kept hard. That QP is always feasible (``u = 0``,
    large ``s``). It counts such calls in ``infeasible``; the result's metrics report
    them, never hidden. A condition that no input can change (coincident agents, an
    agent at an obstacle's centre) and that fails also counts as infeasible. Whatever
    the solver returns, the input is finally brought inside the bound polytope
    (:meth:`within_bounds`), so the filter never returns an input outside the bounds.

    Parameters
    ----------
    nominal
        The protocol whose input is filtered (saturation, if any, is the filter's
        ``u_max``: pass the unsaturated protocol).
    field
        Obstacles.
    margin
        Extra clearance beyond ``r`` (m).
    d_min
        Minimum inter-agent distance (m); 0 turns the pair constraints off. Scenarios
        default it to :func:`default_d_min`, ``collision_distance + margin``: a pair
        held on the collision threshold itself would graze the agent event.
    k0, k1
        ECBF gains; ``s² + k1 s + k0`` must have real negative roots (default
        ``(s + 2)²``).
    u_max, mode
        Input bound (m/s²) and its kind, ``"norm"`` or ``"component"``; ``None``: none.
    """

    #: Weight of the squared slacks of the least-violating QP (slacks in m/s²).
    SLACK_PENALTY = 1e6

    def __init__(
        self,
        nominal: Protocol,
        field: ObstacleField,
        *,
        margin: float = 0.1,
        d_min: float = 0.0,
        k0: float = 4.0,
        k1: float = 4.0,
        u_max: float | None = None,
        mode: str = "norm",
    ):
        self.inner, self.field = nominal, field
        self.margin, self.d_min, self.k0, self.k1 = margin, d_min, k0, k1
        self.u_max, self.mode = u_max, mode
        self.moving = any(o.moving for o in field.obstacles)
        self.name = nominal.name + "+cbf"
        self.terms = nominal.terms
        self.infeasible = 0
        self.unsolved = 0  # relaxed QPs quadprog failed on (the last resort was used)
        self.calls = 0

    def control_terms(self, x, v, t=0.0):
        return self.inner.control_terms(x, v, t)

    def lyapunov(self, x, v):
        return self.inner.lyapunov(x, v)

    def barriers(self, x, t=0.0):
        """Barrier values: obstacles ``(..., n, m)`` and pairs ``(..., n, n)`` (or None);
        ``t`` (a float or ``(...)``) places moving obstacles (§11.7)."""
        rel = obstacle_offsets(x, self.field, t, self.moving)
        h_obs = (rel * rel).sum(-1) - (self.field.radius + self.margin) ** 2
        h_pair = None
        if self.d_min > 0:
            dx = x[..., :, None, :] - x[..., None, :, :]
            h_pair = (dx * dx).sum(-1) - self.d_min**2
        return h_obs, h_pair

    def control(self, x, v, t=0.0):
        u_nom = self.inner.control(x, v, t)
        if x.ndim == 2:
            return self._filter(x, v, u_nom, t)
        flat_x = x.reshape((-1,) + x.shape[-2:])
        flat_v = v.reshape(flat_x.shape)
        flat_u = u_nom.reshape(flat_x.shape)
        # One time per state: a float for all, or an array of shape x.shape[:-2].
        flat_t = np.broadcast_to(np.asarray(t, dtype=float), x.shape[:-2]).reshape(-1)
        out = np.stack(
            [
                self._filter(a, b, c, float(tk))
                for a, b, c, tk in zip(flat_x, flat_v, flat_u, flat_t, strict=True)
            ]
        )
        return out.reshape(x.shape)

    def constraints(self, x, v, t: float = 0.0):
        """Rows ``G u <= h`` of the CBF conditions for one state ``(n, d)`` at time ``t``.

        A moving obstacle (docs/equations.md §11.7) enters with its centre ``c = O_k(t)``
        and velocity ``v_c``: ``h = |x_i - c|² - (r + margin)²``, ``ḣ = 2 rel·(v_i - v_c)``
        and ``ḧ = 2|v_i - v_c|² + 2 rel·u_i`` (``a_c = 0``: the motion is piecewise
        linear), so the row's constant is ``2|v_i - v_c|² + k1 ḣ + k0 h``.
        """
        n, d = x.shape
        rows, rhs = [], []
        if self.moving:
            rel = x[:, None, :] - centers_at(self.field.obstacles, t)  # (n, m, d)
            dv = v[:, None, :] - velocities_at(self.field.obstacles, t)  # (n, m, d)
            h = (rel * rel).sum(-1) - (self.field.radius + self.margin) ** 2
            hdot = 2.0 * (rel * dv).sum(-1)
            vv = (dv * dv).sum(-1)  # (n, m): |v_i - v_c|² per obstacle
        else:
            rel = x[:, None, :] - self.field.centers  # (n, m, d)
            h = (rel * rel).sum(-1) - (self.field.radius + self.margin) ** 2
            hdot = 2.0 * (rel * v[:, None, :]).sum(-1)
            vv = np.broadcast_to((v * v).sum(-1)[:, None], h.shape)
        for i in range(n):
            for k in range(rel.shape[1]):
                g = np.zeros(n * d)
                # 2 rel·u_i >= -2|v_i - v_c|² - k1 ḣ - k0 h   <=>   -2 rel·u_i <= ...
                g[i * d : (i + 1) * d] = -2.0 * rel[i, k]
                rows.append(g)
                rhs.append(2.0 * vv[i, k] + self.k1 * hdot[i, k] + self.k0 * h[i, k])
        if self.d_min > 0:
            for i in range(n):
                for j in range(i + 1, n):
                    dx, dv = x[i] - x[j], v[i] - v[j]
                    hij = dx @ dx - self.d_min**2
                    g = np.zeros(n * d)
                    g[i * d : (i + 1) * d] = -2.0 * dx
                    g[j * d : (j + 1) * d] = 2.0 * dx
                    rows.append(g)
                    rhs.append(2.0 * dv @ dv + self.k1 * 2.0 * dx @ dv + self.k0 * hij)
        if not rows:
            return np.zeros((0, n * d)), np.zeros(0)
        return np.array(rows), np.array(rhs)

    def _faces(self, d):
        """Outward normals ``(f, d)`` and offset of one agent's bound polytope."""
        if self.mode == "norm" and d == 2:
            ang = 2 * np.pi * np.arange(16) / 16
            faces = np.column_stack([np.cos(ang), np.sin(ang)])
            return faces, self.u_max * np.cos(np.pi / 16)  # inscribed: vertices on the circle
        faces = np.vstack([np.eye(d), -np.eye(d)])
        return faces, self.u_max / (np.sqrt(d) if self.mode == "norm" else 1.0)

    def _bounds(self, n, d):
        if self.u_max is None:
            return np.zeros((0, n * d)), np.zeros(0)
        faces, limit = self._faces(d)
        blocks = [np.kron(np.eye(n)[i : i + 1], faces) for i in range(n)]
        return np.vstack(blocks), np.full(faces.shape[0] * n, limit)

    def within_bounds(self, u: np.ndarray) -> np.ndarray:
        """``u`` ``(n, d)`` with each agent's input scaled into its bound polytope.

        A no-op up to rounding for a QP solution (it already lies inside); it makes
        the bound exact whatever the solver returned: ``‖u_i‖ <= u_max`` (or
        ``|u_ik| <= u_max``) always holds for the result.
        """
        if self.u_max is None:
            return u
        faces, limit = self._faces(u.shape[-1])
        if faces.shape[0] == 2 * u.shape[-1]:  # a box
            return np.clip(u, -limit, limit)
        reach = (u @ faces.T).max(-1, keepdims=True)  # the polytope's gauge times limit
        return u * np.minimum(1.0, limit / np.maximum(reach, np.finfo(float).tiny))

    def _filter(self, x, v, u_nom, t: float = 0.0):
        import qpsolvers

        self.calls += 1
        n, d = x.shape
        G, h = self.constraints(x, v, t)
        Gb, hb = self._bounds(n, d)
        q = u_nom.ravel()
        if (G @ q <= h).all() and (Gb @ q <= hb).all():
            return u_nom
        # Unit gradients: the QP is then as well conditioned as the geometry allows, and
        # a row that no input moves (coincident agents) is left out (it holds or it fails
        # whatever u is).
        norm = np.sqrt((G * G).sum(-1))
        live = norm > 1e-12 * max(1.0, float(np.abs(x).max()))
        stuck = bool((h[~live] < 0).any())
        G, h = G[live] / norm[live, None], h[live] / norm[live]
        if G.shape[0] == 1 and Gb.shape[0] == 0:
            g = G[0]  # one half-space: the projection is the closed-form answer
            self.infeasible += stuck
            return (q - max(0.0, g @ q - h[0]) * g).reshape(n, d)
        sol = q  # no row left that u can change
        if G.shape[0] + Gb.shape[0]:
            sol = qpsolvers.solve_qp(
                np.eye(n * d), -q, np.vstack([G, Gb]), np.concatenate([h, hb]), solver="quadprog"
            )
        if sol is None or not np.isfinite(sol).all():
            stuck = True
            sol = self._relaxed(q, G, h, Gb, hb)
        self.infeasible += stuck
        return self.within_bounds(sol.reshape(n, d))

    def _relaxed(self, q, G, h, Gb, hb):
        """Least-violating input: unit-gradient CBF rows ``G u - s <= h`` with slacks
        penalised ``SLACK_PENALTY ‖s‖²`` (optimal ``s >= 0`` without asking), bounds hard.

        Feasible by construction; should quadprog still fail, the nominal input
        (brought into the bounds by the caller) is the answer, as the last resort.
        """
        import qpsolvers

        m, nv = G.shape[0], q.size
        P = np.diag(np.concatenate([np.ones(nv), np.full(m, self.SLACK_PENALTY)]))
        qq = np.concatenate([-q, np.zeros(m)])
        G1 = np.hstack([G, -np.eye(m)])
        G2 = np.hstack([Gb, np.zeros((Gb.shape[0], m))])
        sol = qpsolvers.solve_qp(
            P, qq, np.vstack([G1, G2]), np.concatenate([h, hb]), solver="quadprog"
        )
        if sol is None or not np.isfinite(sol).all():
            self.unsolved += 1
            return q.copy()
        return sol[:nv]

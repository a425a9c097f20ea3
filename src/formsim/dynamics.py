"""The closed loop of eq. (1): state layout, events and failure diagnosis.

Wang & Li 2020, eq. (1): ``dx_i/dt = v_i``, ``dv_i/dt = u_i``, with ``u`` from a
protocol (:mod:`formsim.protocols`). The flat state is ``y = [x.ravel(), v.ravel()]``
with ``x, v`` of shape ``(n, d)``. Dynamics return derivatives and never integrate
themselves: :mod:`formsim.integrate` does.
"""

from __future__ import annotations

import numpy as np

from .integrate import Event
from .integrate.events import obstacle_screen, pair_screen
from .integrate.outcomes import Outcome
from .model.obstacles import ObstacleField
from .protocols.build import build_protocol
from .protocols.paper import PaperProtocol
from .scenario import Scenario

__all__ = ["ClosedLoop"]


class ClosedLoop:
    """The double integrators of eq. (1) under a protocol, as ``dy/dt = f(t, y)``.

    The flat state is ``y = [x.ravel(), v.ravel()]`` with ``x, v`` of shape ``(n, d)``.
    """

    def __init__(self, scenario: Scenario, protocol=None):
        self.scenario = scenario
        self.protocol = protocol if protocol is not None else build_protocol(scenario)
        self.n, self.d = scenario.n, scenario.dim
        self._m = self.n * self.d
        self.field = ObstacleField(scenario.obstacles, scenario.dim)
        # Whether two agents can reach the same point. The paper's pair barrier (eq. 9)
        # is infinite there, so an unsaturated PaperProtocol never lets them; bounded
        # laws (Olfati-Saber's φ_α, linear consensus, saturation, the CBF's QP) can.
        self.can_merge = self.n > 1 and not isinstance(self.protocol, PaperProtocol)

    def pack(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.concatenate([np.ravel(x), np.ravel(v)])

    def unpack(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = y.shape[:-1] + (self.n, self.d)
        return y[..., : self._m].reshape(shape), y[..., self._m :].reshape(shape)

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        x, v = self.unpack(y)
        out = np.concatenate([v.ravel(), self.protocol.control(x, v, t).ravel()])
        if not np.isfinite(out).all() and np.isfinite(y).all():
            # A finite state with a non-finite input: kept so that a failed run can
            # name the agents at fault (see diagnose).
            self.last_nonfinite = (t, y.copy())
        return out

    last_nonfinite: tuple[float, np.ndarray] | None = None

    def _max_speed(self, t, y) -> float:
        v = self.unpack(y)[1]
        return float(np.sqrt((v * v).sum(-1)).max())

    # -- events ---------------------------------------------------------------
    def events(self) -> list[Event]:
        evs = []
        f = self.field
        if len(f):

            def g_obstacle(t, y):
                return float(f.clearance(self.unpack(y)[0], self._when(t)).min())

            def describe_obstacle(t, y):
                i, k = self.obstacle_contact(y, t)
                return Outcome.EVENT_OBSTACLE.message(t=t, agent=i, obstacle=k, radius=f.radius[k])

            screen = obstacle_screen(self.n, self.d, f.centers, f.radius)
            evs.append(Event("obstacle", g_obstacle, describe_obstacle, self._max_speed, screen))
        dmin = self.scenario.collision_distance
        if self.n > 1 and dmin > 0:
            iu = np.triu_indices(self.n, 1)

            def g_agents(t, y):
                x = self.unpack(y)[0]
                return float(np.linalg.norm(x[iu[0]] - x[iu[1]], axis=-1).min() - dmin)

            def describe_agents(t, y):
                i, j = self.agent_contact(y)
                return Outcome.EVENT_AGENTS.message(t=t, i=i, j=j, distance=dmin)

            def relative_speed(t, y):
                return 2.0 * self._max_speed(t, y)

            screen = pair_screen(self.n, self.d, dmin, squared=False)
            evs.append(Event("agents", g_agents, describe_agents, relative_speed, screen))
        elif self.can_merge:
            # Without a collision distance, coincident agents are still a collision (at
            # distance 0): V of eq. (17) is undefined there. No rate bound: a distance
            # touches 0 without going below it, so only states the probes see can show
            # it, and a scan would only graze.
            iu = np.triu_indices(self.n, 1)

            def g_coincide(t, y):
                x = self.unpack(y)[0]
                dx = x[iu[0]] - x[iu[1]]
                return float((dx * dx).sum(-1).min())  # 0 exactly where V is NaN

            def describe_coincide(t, y):
                return self.coincidence_message(t, *self.agent_contact(y))

            screen = pair_screen(self.n, self.d, 0.0, squared=True)
            evs.append(Event("agents", g_coincide, describe_coincide, None, screen))
        return evs

    @staticmethod
    def coincidence_message(t: float, i: int, j: int) -> str:
        return Outcome.EVENT_COINCIDE.message(t=t, i=i, j=j)

    def first_coincidence(self, x: np.ndarray) -> tuple[int, int, int] | None:
        """The first sample of ``x`` ``(T, n, d)`` where two agents coincide, as
        ``(k, i, j)``, or None. Coincide: their squared distance is 0 (or underflows to
        0), where V of eq. (17) is NaN."""
        first = None
        for i in range(self.n - 1):
            dx = x[:, i + 1 :] - x[:, i : i + 1]
            hit = np.flatnonzero(((dx * dx).sum(-1) == 0).any(axis=1))
            if hit.size and (first is None or hit[0] < first[0]):
                k = int(hit[0])
                dk = dx[k]
                first = (k, i, i + 1 + int(np.flatnonzero((dk * dk).sum(-1) == 0)[0]))
        return first

    def _when(self, t):
        """``t`` where an obstacle moves (§11.7), else None (the still arithmetic)."""
        return t if any(o.moving for o in self.field.obstacles) else None

    def obstacle_contact(self, y, t=None) -> tuple[int, int]:
        """``(agent, obstacle)`` of the least clearance at state ``y`` (at time ``t``)."""
        c = self.field.clearance(self.unpack(y)[0], None if t is None else self._when(t))
        i, k = np.unravel_index(np.argmin(c), c.shape)
        return int(i), int(k)

    def agent_contact(self, y) -> tuple[int, int]:
        x = self.unpack(y)[0]
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        d[np.diag_indices_from(d)] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        return int(min(i, j)), int(max(i, j))

    def diagnose(self, t: float, y) -> tuple[tuple[int, ...], str]:
        """Agents whose input is non-finite (or the closest pair), and a sentence.

        Uses the last state at which the right-hand side was non-finite, if any, else
        ``(t, y)``.
        """
        if self.last_nonfinite is not None:
            t, y = self.last_nonfinite
        x, v = self.unpack(y)
        with np.errstate(all="ignore"):
            u = self.protocol.control(x, v, t)
        bad = tuple(int(i) for i in np.flatnonzero(~np.isfinite(u).all(axis=1)))
        if bad:
            return bad, f"non-finite input for agent(s) {list(bad)} at t={t:.6g} s"
        if self.n > 1:
            i, j = self.agent_contact(y)
            dist = float(np.linalg.norm(x[i] - x[j]))
            return (i, j), f"closest agents {i} and {j} are {dist:.3g} m apart"
        return (), "no agent has a non-finite input at the last finite state"

    def stiffest(self, t: float, y) -> tuple[tuple[int, ...], str]:
        """The agent with the largest input at ``(t, y)``, what is nearest it, and a sentence.

        For a run whose step size collapsed (or that ran out of steps) at the finite state
        ``(t, y)``: the largest ``||u_i||`` (eq. 1's acceleration) sets the time scale
        the integrator had to resolve. The sentence names that agent, the obstacle whose
        surface is nearest it and the agent nearest it, with the distances and the time,
        e.g. ``at t=3.2e-30 s agent 1 has the largest input (||u|| = 1.2e+45 m/s^2),
        3.55e-15 m from the surface of obstacles[2] and 0.922 m from agent 0``.
        Agents with a non-finite input are named as by :meth:`diagnose`.

        Returns
        -------
        agents : tuple of int
            ``(i,)``, or ``(i, j)`` with the nearest agent ``j``.
        sentence : str
        """
        x, v = self.unpack(np.asarray(y, dtype=float))
        with np.errstate(all="ignore"):
            u = self.protocol.control(x, v, t)
            bad = np.flatnonzero(~np.isfinite(u).all(axis=1))
            if bad.size:
                agents = tuple(int(i) for i in bad)
                return agents, f"non-finite input for agent(s) {list(agents)} at t={t:.6g} s"
            mag = _norms(u)
            i = int(np.argmax(mag))
            words = [f"at t={t:.6g} s agent {i} has the largest input (||u|| = {mag[i]:.3g} m/s^2)"]
            if len(self.field):
                c = self.field.clearance(x, self._when(t))[i]
                k = int(np.argmin(c))
                words.append(f"{c[k]:.3g} m from the surface of obstacles[{k}]")
            agents: tuple[int, ...] = (i,)
            if self.n > 1:
                dist = _norms(x - x[i])
                dist[i] = np.inf
                j = int(np.argmin(dist))
                words.append(f"{dist[j]:.3g} m from agent {j}")
                agents = (i, j)
        return agents, words[0] + (", " + " and ".join(words[1:]) if len(words) > 1 else "")


def _norms(a: np.ndarray) -> np.ndarray:
    """``||a_i||`` over the last axis, without overflow in the squares (``hypot``)."""
    return np.hypot.reduce(a, axis=-1) if a.shape[-1] > 1 else np.abs(a[..., 0])

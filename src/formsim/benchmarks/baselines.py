"""What a researcher writes first: scipy ``solve_ivp`` on hand-written right-hand sides.

Both implement Wang & Li 2020, eq. (16) with the paper's kernel, as the benchmark's
baselines (case a). They are deliberately plain, not formsim's code.
"""

from __future__ import annotations

import numpy as np


def loop_rhs(scenario):
    """A per-agent Python-loop right-hand side ``f(t, y)`` (lists of floats)."""
    n, d = scenario.n, scenario.dim
    a, beta, gamma = scenario.protocol.a, scenario.protocol.beta, scenario.protocol.gamma
    h = scenario.formation.distances.tolist()
    adj = scenario.graph.adjacency.tolist()
    obs = [(o.center.tolist(), o.radius, o.detection_radius) for o in scenario.obstacles]

    def f(t, y):
        x = [[y[i * d + k] for k in range(d)] for i in range(n)]
        v = [[y[n * d + i * d + k] for k in range(d)] for i in range(n)]
        out = [0.0] * (2 * n * d)
        for i in range(n):
            u = [0.0] * d
            for j in range(n):
                if j == i:
                    continue
                diff = [x[i][k] - x[j][k] for k in range(d)]
                s = sum(c * c for c in diff)
                coef = 2.0 * a * (s - h[i][j] ** 2) / (s * s)
                for k in range(d):
                    u[k] -= coef * diff[k]
                if adj[i][j] > 0:
                    e = [v[i][k] - v[j][k] for k in range(d)]
                    den = 1.0 + sum(c * c for c in e)
                    for k in range(d):
                        u[k] -= adj[i][j] * beta * e[k] / den
            for center, r, big_r in obs:
                rel = [x[i][k] - center[k] for k in range(d)]
                q = sum(c * c for c in rel)
                if q <= big_r * big_r:
                    coef = -4.0 * gamma * (big_r**2 - r**2) * (big_r**2 - q) / (q - r * r) ** 3
                    for k in range(d):
                        u[k] -= coef * rel[k]
            for k in range(d):
                out[i * d + k] = v[i][k]
                out[n * d + i * d + k] = u[k]
        return out

    return f


def vector_rhs(scenario):
    """A vectorised numpy right-hand side ``f(t, y)``, written the usual way."""
    n, d = scenario.n, scenario.dim
    a, beta, gamma = scenario.protocol.a, scenario.protocol.beta, scenario.protocol.gamma
    h2 = scenario.formation.distances**2
    adj = scenario.graph.adjacency
    eye = np.eye(n, dtype=bool)
    centers = np.array([o.center for o in scenario.obstacles]).reshape(-1, d)
    r2 = np.array([o.radius**2 for o in scenario.obstacles])
    big_r2 = np.array([o.detection_radius**2 for o in scenario.obstacles])

    def f(t, y):
        x = y[: n * d].reshape(n, d)
        v = y[n * d :].reshape(n, d)
        diff = x[:, None, :] - x[None, :, :]
        s = (diff**2).sum(-1)
        s[eye] = 1.0
        coef = 2.0 * a * (s - h2) / s**2
        coef[eye] = 0.0
        u = -(coef[..., None] * diff).sum(1)
        e = v[:, None, :] - v[None, :, :]
        u -= (adj[..., None] * beta * e / (1.0 + (e**2).sum(-1))[..., None]).sum(1)
        if len(r2):
            rel = x[:, None, :] - centers
            q = (rel**2).sum(-1)
            inside = q <= big_r2
            with np.errstate(divide="ignore", invalid="ignore"):
                c = -4.0 * gamma * (big_r2 - r2) * (big_r2 - q) / (q - r2) ** 3
            c = np.where(inside, c, 0.0)
            u -= (c[..., None] * rel).sum(1)
        return np.concatenate([v.ravel(), u.ravel()])

    return f


def scipy_final_state(f, scenario, rtol: float, atol: float) -> tuple[np.ndarray, int]:
    """Integrate with ``solve_ivp(method="DOP853")``; return the final state and nfev."""
    from scipy.integrate import solve_ivp

    y0 = np.concatenate([scenario.positions.ravel(), scenario.velocities.ravel()])
    tf = scenario.time.t_final
    t_eval = np.linspace(0.0, tf, int(round(tf / scenario.time.dt)) + 1)
    sol = solve_ivp(f, (0.0, tf), y0, method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(sol.message)
    return sol.y[:, -1], int(sol.nfev)

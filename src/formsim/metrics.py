"""Metrics of a run, and the claims C1-C5 of Theorem 1 (docs/equations.md §9), with numbers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scenario.budget import PAIR_BLOCK_BYTES

__all__ = [
    "METRICS",
    "CLAIMS",
    "Metric",
    "metric_label",
    "compute_metrics",
    "formation_error_series",
    "velocity_disagreement_series",
]


@dataclass(frozen=True)
class Metric:
    """What one key of :func:`compute_metrics`'s dict means.

    Attributes
    ----------
    unit : str
        SI unit of the value (``""`` if it has none).
    label : str
        A short name for table headers and axis labels (without the unit).
    description : str
        One line: how the value is computed.
    """

    unit: str
    label: str
    description: str


#: Every numeric metric of a run, in the order :func:`compute_metrics` returns them:
#: the one table that commands, figures and tests read names, units and labels from.
METRICS: dict[str, Metric] = {
    "formation_error": Metric(
        "m", "final formation error", "max over pairs of | ||x_i - x_j|| - h_ij | at the end"
    ),
    "velocity_disagreement": Metric(
        "m/s", "final velocity disagreement", "max over agents of ||v_i - mean v|| at the end"
    ),
    "convergence_time": Metric(
        "s",
        "convergence time",
        "earliest output time after which both errors stay below their tolerances; None if never",
    ),
    "min_agent_distance": Metric(
        "m",
        "min inter-agent distance",
        "min over continuous time (each step's dense output) and pairs of ||x_i - x_j||",
    ),
    "min_obstacle_clearance": Metric(
        "m",
        "min obstacle clearance",
        "per obstacle, min over continuous time (each step's dense output) and agents of "
        "δ_ik - r_k (0 at a located contact)",
    ),
    "control_effort": Metric(
        "m²/s³", "control effort", "∫ Σ_i ||u_i||² dt (trapezoid rule on the output grid)"
    ),
    "lyapunov_initial": Metric("m²/s²", "initial V", "V of eq. (17) at the first sample"),
    "lyapunov_final": Metric("m²/s²", "final V", "V of eq. (17) at the last sample"),
    "lyapunov_max_increase": Metric(
        "m²/s²", "largest increase of V", "max over consecutive samples of V(t_k+1) - V(t_k)"
    ),
    "max_control": Metric("m/s²", "peak ‖u‖", "max over samples and agents of ||u_i||"),
    "t_final": Metric("s", "end time", "the last sample's time, or the event's"),
}

#: The claims of Theorem 1 that ``compute_metrics(...)["claims"]`` checks (docs/equations.md §9).
CLAIMS = ("C1", "C2", "C3", "C4", "C5")


def metric_label(name: str) -> str:
    """``"final formation error (m)"``: a metric's label with its unit, if it has one."""
    m = METRICS[name]
    return f"{m.label} ({m.unit})" if m.unit else m.label


#: Bytes that one block of ``(samples, rows, n, d)`` pair differences may take in
#: :func:`formation_error_series` and the minimum pair distance: past it they go over
#: blocks of samples (and of agent rows, when one sample alone is larger), so memory is
#: ``O(PAIR_BUDGET)`` whatever ``n`` and ``T``. Each pair's value is computed as in one
#: pass over all of them, so the results are the same bit for bit.
PAIR_BUDGET = PAIR_BLOCK_BYTES


def _pair_blocks(T: int, n: int, d: int):
    """``(samples, rows)`` slices covering ``(T, n)`` whose ``(samples, rows, n, d)``
    float64 pair differences fit :data:`PAIR_BUDGET` (one sample and one row at least)."""
    per_sample = 8 * n * n * d
    if per_sample <= PAIR_BUDGET:
        step = max(1, PAIR_BUDGET // per_sample)
        for lo in range(0, T, step):
            yield slice(lo, lo + step), slice(0, n)
        return
    rows = max(1, PAIR_BUDGET // (8 * n * d))
    for k in range(T):
        for lo in range(0, n, rows):
            yield slice(k, k + 1), slice(lo, lo + rows)


def formation_error_series(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``max_{i,j} | ||x_i - x_j|| - h_ij |`` per sample; ``x`` is ``(T, n, d)`` -> ``(T,)``.

    In blocks of samples and agent rows of at most :data:`PAIR_BUDGET` bytes.
    """
    T, n, d = x.shape
    if T * n * n * d * 8 <= PAIR_BUDGET:
        diff = x[:, :, None, :] - x[:, None, :, :]
        return np.abs(np.sqrt(np.einsum("...k,...k->...", diff, diff)) - h).max(axis=(1, 2))
    out = np.full(T, -np.inf)
    for ts, rs in _pair_blocks(T, n, d):
        diff = x[ts, rs, None, :] - x[ts, None, :, :]
        err = np.abs(np.sqrt(np.einsum("...k,...k->...", diff, diff)) - h[rs]).max(axis=(1, 2))
        out[ts] = np.maximum(out[ts], err)
    return out


def velocity_disagreement_series(v: np.ndarray) -> np.ndarray:
    """``max_i ||v_i - mean_j v_j||`` per sample; ``v`` is ``(T, n, d)`` -> ``(T,)``."""
    return np.linalg.norm(v - v.mean(axis=1, keepdims=True), axis=-1).max(axis=1)


def _min_pair_distance(x: np.ndarray) -> float | None:
    T, n, d = x.shape
    if n < 2:
        return None
    if T * n * n * d * 8 <= PAIR_BUDGET:
        i, j = np.triu_indices(n, 1)
        return float(np.linalg.norm(x[..., i, :] - x[..., j, :], axis=-1).min())
    best = np.inf
    for ts, rs in _pair_blocks(T, n, d):
        diff = x[ts, rs, None, :] - x[ts, None, :, :]  # rows i against every j
        dist = np.linalg.norm(diff, axis=-1)
        upper = np.arange(n)[None, :] > np.arange(n)[rs, None]  # the pairs j > i
        if upper.any():
            best = min(best, float(dist[:, upper].min()))
    return best


def _max_norm(u: np.ndarray) -> float:
    """``max ||u_i||`` over samples and agents; without overflow where ``u`` is finite."""
    peak = float(np.linalg.norm(u, axis=-1).max())
    if np.isinf(peak) and np.isfinite(u).all():  # the squares overflowed, not the norm
        peak = float(np.hypot.reduce(u, axis=-1).max() if u.shape[-1] > 1 else np.abs(u).max())
    return peak


def _finite(value):
    """``value`` as a float, or None where it is None or not finite (an overflow)."""
    return None if value is None or not np.isfinite(value) else float(value)


def _claim(holds: bool, value, note: str, tested: bool = True) -> dict:
    val = _finite(value)
    return {"holds": bool(holds), "value": val, "note": note, "tested": bool(tested)}


def compute_metrics(
    scenario,
    t: np.ndarray,
    x: np.ndarray,
    v: np.ndarray,
    u: np.ndarray,
    lyapunov: np.ndarray,
    status: str,
    event=None,
    overflowed: list | None = None,
    extrema=None,
) -> dict:
    """All metrics of one run.

    Parameters
    ----------
    scenario : Scenario
    t : ndarray, shape (T,)
    x, v, u : ndarray, shape (T, n, d)
        Stored samples (all finite).
    lyapunov : ndarray, shape (T,)
        ``V`` of eq. (17) at the samples.
    status : str
        ``"ok"``, ``"collision"`` or ``"diverged"``.
    event : EventInfo or None
        Where the run stopped; its state counts for distances and clearances.
    overflowed : list, optional
        Gets the names of the metrics that overflowed (``"control_effort"``,
        ``"min_obstacle_clearance[1]"``, ...), which are ``None``.
    extrema : Extrema, optional
        The minima over continuous time (:class:`formsim.integrate.extrema.Extrema`,
        ``Solution.extrema``): ``min_agent_distance``, ``min_obstacle_clearance`` and C3
        use them (with the event state); without, the minima over the samples.

    Returns
    -------
    dict
        The keys listed in the core issue (``formation_error``, ...,
        ``claims``) plus ``t_final``. Values are finite floats, lists, ``None`` (not
        applicable, e.g. never converged, or not finite: an overflow) or, for
        ``claims``, dicts.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # overflows become None below
        metrics, clear, ef, ev, inside_zone, max_inc = _raw_metrics(
            scenario, t, x, v, u, lyapunov, status, event, extrema
        )
    hit_obstacle = event is not None and event.obstacle is not None
    metrics["claims"] = _claims(
        scenario, t, ef, ev, clear, inside_zone, lyapunov, max_inc, status, hit_obstacle
    )
    # Positions or speeds near the float range overflow squares and sums: such a metric
    # is not defined (None), never inf or NaN.
    lost = overflowed if overflowed is not None else []
    for key, value in metrics.items():
        if isinstance(value, float) and not np.isfinite(value):
            metrics[key] = None
            lost.append(key)
    metrics["min_obstacle_clearance"] = [_finite(c) for c in clear]
    lost.extend(f"min_obstacle_clearance[{k}]" for k, c in enumerate(clear) if _finite(c) is None)
    return metrics


def _raw_metrics(scenario, t, x, v, u, lyapunov, status, event, extrema=None):
    """The metrics as computed, overflows (inf, NaN) included; see :func:`compute_metrics`."""
    h = scenario.formation.distances
    ftol, vtol = scenario.formation_tolerance, scenario.velocity_tolerance
    ef = formation_error_series(x, h)
    ev = velocity_disagreement_series(v)
    ok = (ef < ftol) & (ev < vtol)
    conv = None
    if status == "ok" and ok[-1]:
        bad = np.flatnonzero(~ok)
        conv = float(t[0] if bad.size == 0 else t[bad[-1] + 1])
    x_all = x if event is None else np.concatenate([x, event.x[None]], axis=0)

    if extrema is None:
        clear = [float(ob.clearance(x_all).min()) for ob in scenario.obstacles]
        min_dist = _min_pair_distance(x_all)
    else:  # continuous time; the event state too (a contact on a failed step's chord)
        x_end = x_all[-1:]
        clear = [
            min(c, float(ob.clearance(x_end).min()))
            for c, ob in zip(extrema.clearance, scenario.obstacles, strict=True)
        ]
        min_dist = extrema.agent_distance
        end = _min_pair_distance(x_end)
        if min_dist is not None and end is not None:
            min_dist = min(min_dist, end)
    if event is not None and event.obstacle is not None:
        clear[event.obstacle] = 0.0  # the located contact, δ = r up to root-finding error
    inside_zone = np.zeros(x.shape[0], dtype=bool)
    for ob in scenario.obstacles:
        inside_zone |= (ob.clearance(x) + ob.radius <= ob.detection_radius).any(axis=1)

    effort = float(np.trapezoid((u * u).sum(axis=(1, 2)), t)) if t.size > 1 else 0.0
    dv = np.diff(lyapunov)
    max_inc = float(dv.max()) if dv.size else 0.0
    metrics = {
        "formation_error": float(ef[-1]),
        "velocity_disagreement": float(ev[-1]),
        "convergence_time": conv,
        "min_agent_distance": min_dist,
        "min_obstacle_clearance": clear,
        "control_effort": effort,
        "lyapunov_initial": float(lyapunov[0]),
        "lyapunov_final": float(lyapunov[-1]),
        "lyapunov_max_increase": max_inc,
        "max_control": _max_norm(u),
        "t_final": float(t[-1] if event is None else event.t),
    }
    return metrics, list(clear), ef, ev, inside_zone, max_inc


def _claims(sc, t, ef, ev, clear, inside_zone, lyap, max_inc, status, hit_obstacle) -> dict:
    ftol, vtol = sc.formation_tolerance, sc.velocity_tolerance
    ended = "" if status == "ok" else f" (run ended early: {status})"
    c1 = _claim(
        status == "ok" and ef[-1] < ftol,
        ef[-1],
        f"final max |‖x_i-x_j‖ - h_ij| vs tolerance {ftol:g} m{ended}",
    )
    c2 = _claim(
        status == "ok" and ev[-1] < vtol,
        ev[-1],
        f"final max ‖v_i - mean v‖ vs tolerance {vtol:g} m/s{ended}",
    )
    if not sc.obstacles:
        c3 = _claim(True, None, "no obstacles in this scenario: vacuous", tested=False)
        c4 = _claim(True, None, "no obstacles in this scenario: vacuous", tested=False)
    else:
        mc = min(clear)
        c3 = _claim(
            not hit_obstacle and mc > 0,
            mc,
            "min over t, i, k of δ_ik - r_k (m); > 0 means no agent entered an obstacle",
        )
        if not inside_zone.any():
            c4 = _claim(
                True,
                None,
                "untested: no agent ever came within a detection radius, so no obstacle was met",
                tested=False,
            )
        elif inside_zone[-1]:
            c4 = _claim(
                False, ef[-1], f"an agent is still within a detection radius at the end{ended}"
            )
        else:
            k_exit = int(np.flatnonzero(inside_zone)[-1])
            c4 = _claim(
                status == "ok" and ef[-1] < ftol,
                ef[-1],
                f"final formation error after the last agent left the detection zones "
                f"at t={t[k_exit + 1]:.3f} s, vs tolerance {ftol:g} m{ended}",
            )
    tol_v = 1e-6 * max(1.0, abs(float(lyap[0])))
    caveat = ""
    if sc.reference is not None:
        caveat = "; the reference term (a departure) adds Σ v_i·u_i^r to dV/dt"
    elif sc.pairs != "all":
        caveat = "; with pairs='graph' eq. (17) is not the energy of the formation law"
    c5 = _claim(
        max_inc <= tol_v,
        max_inc,
        f"max V(t_k+1) - V(t_k) over samples; holds if <= {tol_v:.2g} "
        f"(1e-6 of max(1, V(0))){caveat}",
    )
    return dict(zip(CLAIMS, (c1, c2, c3, c4, c5), strict=True))

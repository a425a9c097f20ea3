"""What the network did in one run (docs/equations.md §11.1-11.4), from its plan.

Everything here reads a :class:`~formsim.model.network.NetworkPlan` (every draw and the
schedule of the run, made before it runs) and the time ``t_end`` the run reached; nothing
reads the trajectory. Links are ordered pairs ``(i, j)``: what receiver ``i`` knows of
sender ``j``, ``i != j``.

The **age of held information** on link ``(i, j)`` at time ``t`` is ``t - s_ij(t)``, where
``s_ij(t)`` is the send time of the state ``i`` holds of ``j``:

* sampled links (§11.2-11.3): the broadcast time ``t_k`` of the last packet delivered at
  or before ``t`` (right-continuous: a packet arriving at ``t`` counts), and 0 while none
  has (the initial state counts as sent at 0). The age rises with slope 1 and drops at
  each delivered arrival: a sawtooth, ``T_s / 2 + τ`` on average over a long run
  without loss;
* continuous links with delay (§11.1): ``x̂_ij(t) = x_j(t - τ_ij)``, with the history
  before 0 the initial state, so the age is ``min(t, τ_ij)`` (0 for a link without delay);
* no link model (actuator noise only): every state is known at once, age 0.

The age is piecewise linear in ``t``, so its mean over ``[0, t_end]`` is integrated
exactly, segment by segment, and its maximum is the supremum over the segments (the
left limit at a drop).
"""

from __future__ import annotations

import math

import numpy as np

from .model.network import NetworkPlan

__all__ = ["MODE_NAMES", "network_report", "age_series", "SERIES_MAX_BREAKS", "SERIES_GRID"]

#: ``NetworkPlan.mode`` -> its name in the report.
MODE_NAMES = {0: "actuator-only", 1: "continuous-delay", 2: "sampled"}

#: The report's age series is exact (the left and right limits at every drop) up to this
#: many distinct arrival times; beyond, it samples :data:`SERIES_GRID` times.
SERIES_MAX_BREAKS = 1000
SERIES_GRID = 2001

# links processed at once, so that a (links, arrivals) block stays near 2**20 entries
_BLOCK = 1 << 20


def _check(plan: NetworkPlan, t_end: float, n: int, d: int) -> float:
    from .errors import FormsimError

    t_end = float(t_end)
    if not (math.isfinite(t_end) and t_end >= 0.0):
        raise FormsimError("t_end", f"must be a finite time >= 0 s, got {t_end!r}")
    if plan.tau.shape != (n, n):
        raise FormsimError("n", f"{n} does not match the plan's {plan.tau.shape[0]} agents")
    if plan.noise.shape[-1] != 2 * d or plan.act_noise.shape[-1] != d:
        raise FormsimError("d", f"{d} does not match the plan's noise arrays")
    return t_end


def _links_of_lag(plan: NetworkPlan, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Receivers and senders of the links with lag ``lags[m]``."""
    ii, jj = np.nonzero(plan.lag_of == m)
    keep = ii != jj
    return ii[keep], jj[keep]


def _blocks(count: int, width: int):
    """Slices of ``range(count)`` whose blocks of ``width`` columns stay near _BLOCK."""
    step = max(1, _BLOCK // max(1, width))
    for a in range(0, count, step):
        yield slice(a, min(a + step, count))


def _held(plan: NetworkPlan, m: int, ii, jj, t_end: float):
    """The arrivals of lag ``m`` by ``t_end`` on links ``(ii, jj)`` (sampled links).

    Returns
    -------
    at : ndarray, shape (A,)
        Arrival times (s), increasing.
    ak : ndarray of int, shape (A,)
        Their broadcasts.
    got : ndarray of bool, shape (len(ii), A)
        Whether each link received each arrival (not lost).
    sent : ndarray, shape (len(ii), A)
        ``s_ij`` just after each arrival: the send time of the last packet received at or
        before it (0: none yet, the initial state).
    """
    sel = (plan.arr_m == m) & (plan.arr_t <= t_end)
    at, ak = plan.arr_t[sel], plan.arr_k[sel]
    got = ~plan.lost[ii[:, None], jj[:, None], ak[None, :]]
    last = np.where(got, np.arange(at.size), -1)
    np.maximum.accumulate(last, axis=1, out=last)
    sent = np.where(last >= 0, plan.send[ak][np.maximum(last, 0)], 0.0)
    return at, ak, got, sent


def _sampled(plan: NetworkPlan, n: int, d: int, t_end: float) -> dict:
    """Counts, exact age integrals and packet-noise sums of the sampled links."""
    delivered = np.zeros((n, n), dtype=np.int64)
    lost = np.zeros((n, n), dtype=np.int64)
    age_int = np.zeros((n, n))
    age_max = np.zeros((n, n))
    sq = np.zeros(2)  # Σ e² of the position, velocity errors of delivered packets
    packets = 0
    for m in range(plan.lags.size):
        ii_all, jj_all = _links_of_lag(plan, m)
        A = int(np.count_nonzero((plan.arr_m == m) & (plan.arr_t <= t_end)))
        for b in _blocks(ii_all.size, A):
            ii, jj = ii_all[b], jj_all[b]
            at, ak, got, sent = _held(plan, m, ii, jj, t_end)
            nd = got.sum(axis=1)
            delivered[ii, jj] = nd
            lost[ii, jj] = at.size - nd
            if at.size:
                # [0, at[0]) holds the initial state (sent at 0): ∫ t dt = at[0]² / 2;
                # [at[e], next[e]) holds sent[:, e]: ∫ (t - s) dt = len (mid - s)
                nxt = np.append(at[1:], t_end)
                seg = nxt - at
                age_int[ii, jj] = 0.5 * at[0] ** 2 + (seg * (0.5 * (at + nxt) - sent)).sum(1)
                age_max[ii, jj] = np.maximum(at[0], (nxt - sent).max(axis=1))
            else:
                age_int[ii, jj] = 0.5 * t_end**2
                age_max[ii, jj] = t_end
            if got.any():
                err = plan.noise[ii[:, None], jj[:, None], ak[None, :]][got]  # (N, 2 d)
                sq += [np.square(err[:, :d]).sum(), np.square(err[:, d:]).sum()]
                packets += err.shape[0]
    return {
        "delivered": delivered,
        "lost": lost,
        "age_int": age_int,
        "age_max": age_max,
        "sq": sq,
        "packets": packets,
    }


def _continuous(plan: NetworkPlan, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``∫_0^t_end min(t, τ_ij) dt`` and ``max = min(t_end, τ_ij)`` per link."""
    c = np.minimum(plan.tau, t_end)
    return 0.5 * c**2 + c * (t_end - c), c


def _rms(sum_sq: float, count: int) -> float | None:
    return math.sqrt(sum_sq / count) if count else None


def network_report(plan: NetworkPlan, t_end: float, n: int, d: int, *, series: bool = True) -> dict:
    """What the network of ``plan`` did over ``[0, t_end]`` (§11.1-11.4), as plain data.

    Parameters
    ----------
    plan : NetworkPlan
        From :func:`formsim.model.network.network_plan` for the run.
    t_end : float
        The time the run reached (s): its ``t_final``, or its event time; at most the
        scenario's ``time.t_final`` (the plan holds nothing later).
    n, d : int
        Agents and dimension (checked against the plan).
    series : bool
        Include ``age_series`` (for the figure).

    Returns
    -------
    dict
        JSON-ready: ints, floats, lists, None; never inf or NaN, None where a quantity
        is undefined (noted per key). ``n x n`` lists are indexed ``[i][j]``: receiver
        ``i``, sender ``j``, with 0 on the diagonal.

        ``mode``
            ``"continuous-delay"``, ``"sampled"`` or ``"actuator-only"``.
        ``period``
            ``T_s`` (s) of sampled links; None otherwise.
        ``lags``
            The distinct delays (s), increasing (``NetworkPlan.lags``).
        ``t_end``, ``links``, ``seed``
            The time reported on (s), ``n (n - 1)``, ``[network] seed``.
        ``packets``
            Sampled links only (None otherwise: no packets). Among the arrivals with
            ``arr_t <= t_end``: ``delivered``, ``lost`` (``n x n`` int),
            ``delivered_total``, ``lost_total``, ``lost_fraction`` (of the arrivals;
            None when there were none). The nominal loss rate is the scenario's
            (``Network.loss_rate``), not the plan's: the caller adds it if wanted.
        ``age``
            ``mean``: over ``[0, t_end]`` and the links, s (None for one agent, or
            ``t_end = 0``); ``max``: over the links and ``[0, t_end]`` (None for one
            agent); ``mean_per_link``: ``n x n`` floats (each link's mean over time;
            all None when ``t_end = 0``; 0 on the diagonal: an agent knows its own
            state).
        ``noise``
            ``position``, ``velocity``: ``{"rms", "count"}`` of the errors the
            delivered packets arrived by ``t_end`` carried, m or m/s per coordinate
            (``count``: coordinates, packets x d; ``rms`` None when 0). The noise has
            zero mean, so the RMS is its realised standard deviation. ``actuator``:
            ``{"rms", "count", "period"}`` of the disturbance (m/s²) over the hold
            periods that began before ``t_end`` (``count``: periods x n x d; ``period``
            ``T_u`` or None).
        ``age_series``
            With ``series``: ``{"t", "mean", "max", "exact"}``, the mean and max age
            over the links at times ``t`` (s). ``exact``: the times are 0, the left and
            right limits at every distinct arrival time (or delay) in ``(0, t_end]`` and
            ``t_end``, so that joining the points draws the curves exactly; else
            :data:`SERIES_GRID` even times (a sawtooth finer than them is aliased).
            None for one agent.
    """
    t_end = _check(plan, t_end, n, d)
    links = n * (n - 1)
    off = ~np.eye(n, dtype=bool)
    mode = int(plan.mode)
    packets = None
    sq, count = np.zeros(2), 0
    if mode == 2:
        s = _sampled(plan, n, d, t_end)
        age_int, age_max = s["age_int"], s["age_max"]
        dt, lt = int(s["delivered"].sum()), int(s["lost"].sum())
        packets = {
            "delivered": s["delivered"].tolist(),
            "lost": s["lost"].tolist(),
            "delivered_total": dt,
            "lost_total": lt,
            "lost_fraction": lt / (dt + lt) if dt + lt else None,
        }
        sq, count = s["sq"], s["packets"] * d
    elif mode == 1:
        age_int, age_max = _continuous(plan, t_end)
    else:
        age_int, age_max = np.zeros((n, n)), np.zeros((n, n))
    age_int[~off], age_max[~off] = 0.0, 0.0
    if t_end > 0:
        per_link = (age_int / t_end).tolist()
        mean = float(age_int[off].sum() / (links * t_end)) if links else None
    else:
        per_link = [[None if i != j else 0.0 for j in range(n)] for i in range(n)]
        mean = None
    # actuator: the hold periods [k T_u, (k + 1) T_u) that began before t_end
    act = plan.act_noise
    started = np.zeros(0, dtype=bool)
    if plan.act_period > 0:
        started = np.arange(act.shape[0]) * plan.act_period < t_end
    held = act[started]
    report = {
        "mode": MODE_NAMES[mode],
        "period": float(plan.period) if mode == 2 else None,
        "lags": [float(x) for x in plan.lags],
        "t_end": t_end,
        "links": links,
        "seed": int(plan.seed),
        "packets": packets,
        "age": {
            "mean": mean,
            "max": float(age_max[off].max()) if links else None,
            "mean_per_link": per_link,
        },
        "noise": {
            "position": {"rms": _rms(float(sq[0]), count), "count": int(count)},
            "velocity": {"rms": _rms(float(sq[1]), count), "count": int(count)},
            "actuator": {
                "rms": _rms(float(np.square(held).sum()), int(held.size)),
                "count": int(held.size),
                "period": float(plan.act_period) if plan.act_period > 0 else None,
            },
        },
    }
    if series:
        report["age_series"] = _report_series(plan, t_end) if links else None
    return report


def age_series(
    plan: NetworkPlan, t, *, left: bool = False, t_end: float = math.inf
) -> tuple[np.ndarray, np.ndarray]:
    """The mean and max age of held information over the links at times ``t``.

    Parameters
    ----------
    plan : NetworkPlan
    t : array_like, shape (T,)
        Times (s), at least 0.
    left : bool
        The limits from the left: a packet arriving exactly at ``t`` not yet counted
        (sampled links; continuous ages have no jumps).
    t_end : float
        Arrivals after this time are ignored (the run ended there).

    Returns
    -------
    mean, max : ndarray, shape (T,)
        Seconds; NaN for one agent (no links).
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    n = plan.tau.shape[0]
    links = n * (n - 1)
    if links == 0:
        return np.full(t.shape, np.nan), np.full(t.shape, np.nan)
    total, top = np.zeros(t.shape), np.full(t.shape, -np.inf)
    off = ~np.eye(n, dtype=bool)
    if plan.mode == 2:
        side = "left" if left else "right"
        for m in range(plan.lags.size):
            ii_all, jj_all = _links_of_lag(plan, m)
            for b in _blocks(ii_all.size, max(t.size, plan.send.size)):
                at, _, _, sent = _held(plan, m, ii_all[b], jj_all[b], t_end)
                e = np.searchsorted(at, t, side=side) - 1  # the last arrival counted
                s = np.where(e >= 0, sent[:, np.maximum(e, 0)], 0.0) if at.size else 0.0
                age = t[None, :] - s
                total += np.broadcast_to(age, (ii_all[b].size, t.size)).sum(axis=0)
                top = np.maximum(top, age.max(axis=0))
    elif plan.mode == 1:
        lag, count = np.unique(plan.tau[off], return_counts=True)  # 0 included: age 0
        age = np.minimum(t[None, :], lag[:, None])
        total = (count[:, None] * age).sum(axis=0)
        top = age.max(axis=0)
    else:
        top = np.zeros(t.shape)
    return total / links, top


def _report_series(plan: NetworkPlan, t_end: float) -> dict:
    """The ``age_series`` entry of :func:`network_report` (see there)."""
    if plan.mode == 2:
        breaks = np.unique(plan.arr_t[(plan.arr_t > 0) & (plan.arr_t <= t_end)])
    elif plan.mode == 1:
        breaks = plan.lags[(plan.lags > 0) & (plan.lags <= t_end)]
    else:
        breaks = np.zeros(0)
    exact = breaks.size <= SERIES_MAX_BREAKS
    if exact and plan.mode != 2:  # continuous in t: the kinks suffice
        times = np.unique(np.concatenate([[0.0], breaks, [t_end]]))
        is_left = np.zeros(times.size, dtype=bool)
    elif exact:
        times = np.concatenate([[0.0], np.repeat(breaks, 2), [t_end]])
        is_left = np.concatenate([[False], np.tile([True, False], breaks.size), [False]])
        if breaks.size and breaks[-1] == t_end:  # the right limit at t_end is the end
            times, is_left = times[:-1], is_left[:-1]
        if t_end == 0:
            times, is_left = times[:1], is_left[:1]
    else:
        times = np.linspace(0.0, t_end, SERIES_GRID)
        is_left = np.zeros(times.size, dtype=bool)
    mean, top = age_series(plan, times, t_end=t_end)
    if is_left.any():
        ml, tl = age_series(plan, times[is_left], left=True, t_end=t_end)
        mean[is_left], top[is_left] = ml, tl
    return {
        "t": times.tolist(),
        "mean": mean.tolist(),
        "max": top.tolist(),
        "exact": bool(exact),
    }

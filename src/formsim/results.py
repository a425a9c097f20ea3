"""Immutable results of single and batched runs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .metrics import Series
    from .model.world import GraphLog

__all__ = ["Result", "BatchResult", "EventInfo"]


@dataclass(frozen=True)
class EventInfo:
    """The event that ended a run.

    Attributes
    ----------
    kind : {"obstacle", "agents", "nonfinite"}
    t : float
        Event time in s (for ``"nonfinite"``: the start of the failed step).
    agents : tuple of int
        Agents involved (from 0).
    obstacle : int or None
        Index into ``scenario.obstacles``.
    x, v : ndarray, shape (n, d)
        State at ``t`` (finite).
    """

    kind: str
    t: float
    agents: tuple[int, ...]
    obstacle: int | None
    x: np.ndarray
    v: np.ndarray


@dataclass(frozen=True, eq=False)
class Result:
    """One simulated run.

    Attributes
    ----------
    scenario : Scenario
    t : ndarray, shape (T,)
        Output times in s. After an event, the samples strictly before it.
    x, v, u : ndarray, shape (T, n, d)
        Positions (m), velocities (m/s) and control inputs (m/s^2).
    u_terms : Mapping[str, ndarray]
        Each protocol term's input, ``(T, n, d)``; they sum to ``u``.
    lyapunov : ndarray, shape (T,)
        ``V`` of eq. (17).
    status : {"ok", "collision", "diverged"}
        How the integration ended; :attr:`outcome` says whether the group formed.
    message : str
    metrics : dict
        See :func:`formsim.metrics.compute_metrics`.
    event : EventInfo or None
    stats : dict
        Solver counters: ``nfev``, ``nsteps``, ``nrejected``, ``method``, ``wall_time``;
        ``backend`` (``"numba"`` or ``"numpy"``, the engine that ran) and ``fallback``
        (why ``backend="auto"`` ran numpy, else None).
    u_nominal : ndarray, shape (T, n, d)
        The protocol's input before actuator saturation or the CBF filter (the sum of
        ``u_terms``); equal to ``u`` when neither applies.
    network : dict or None
        What the network did (§11.1-11.4): :func:`formsim.metrics_network.network_report`
        of the run's plan; None for a run without a network or actuator noise.
    world_log : GraphLog or None
        The graph the run used over time (§11.5-11.6,
        :class:`formsim.model.world.GraphLog`); None for a fixed graph.
    world : dict or None
        What that graph did: :func:`formsim.metrics_world.world_report` of
        ``world_log``; None for a fixed graph.
    series : Series or None
        The per-sample quantities the run's metrics were reduced from
        (:class:`formsim.metrics.Series`, one entry per sample of ``t``):
        ``formation_error`` (m), ``velocity_disagreement`` (m/s), ``min_pair_distance``
        (m), ``clearance`` ``(T, m)`` (m, per obstacle), ``control_norm2`` (m²/s⁴),
        ``max_control`` (m/s²), ``lyapunov`` ``V`` (m²/s²), ``lyapunov_rate`` ``dV/dt``
        (m²/s³, or None), ``inside_zone`` and ``finite`` (flags), and the inputs
        ``u``, ``u_nominal``, ``u_terms`` (m/s², the same arrays as above); units in
        :data:`formsim.metrics.SERIES_UNITS`. None for a Result built by hand.
    """

    scenario: object
    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    u: np.ndarray
    u_terms: Mapping[str, np.ndarray]
    lyapunov: np.ndarray
    status: str
    message: str
    metrics: dict
    event: EventInfo | None = None
    stats: dict = field(default_factory=dict)
    u_nominal: np.ndarray | None = None
    network: dict | None = None
    world_log: GraphLog | None = None
    world: dict | None = None
    series: Series | None = None

    @property
    def ok(self) -> bool:
        """Whether the integration reached ``t_final`` (not whether the group formed:
        see :attr:`outcome`)."""
        return self.status == "ok"

    @property
    def outcome(self) -> str:
        """What happened: ``"formed"``, ``"not formed"``, ``"trapped"``, ``"collision"`` or
        ``"diverged"`` (:mod:`formsim.outcome`)."""
        from .outcome import classify

        m = self.metrics
        return classify(self.status, m["claims"]["C1"]["holds"], m.get("trapped_time"))

    def plot(self, kind: str = "paths", ax=None, **kwargs):
        """Draw one of the standard figures; see :func:`formsim.outputs.plotting.plot`.

        Without ``ax`` the figure is made by ``matplotlib.pyplot.figure``, so pyplot
        manages it (``plt.show()`` shows it; close it with ``plt.close(fig)``); with
        ``ax``, it is drawn on the caller's axes. (``formsim run`` writes its figures
        without pyplot.)
        """
        from .outputs import plotting

        return plotting.plot(self, kind, ax=ax, pyplot=ax is None, **kwargs)

    @property
    def t_end(self) -> float:
        """The end of the run in s: its event's time, else the last sample's."""
        if self.event is not None:
            return max(float(self.event.t), float(self.t[-1]))
        return float(self.t[-1])

    def sol(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities at any time(s) in ``[t[0], t_end]``.

        A cubic Hermite interpolation of the stored samples
        (:func:`formsim.integrate.hermite.hermite`; the run's own dense output is not
        kept): positions from ``(x, v)``, velocities from ``(v, u)`` (``dv/dt = u``,
        eq. 1), both exact where the motion is cubic and ``O(dt⁴)`` accurate for a
        smooth one, ``dt`` the output interval. Between the last sample and an event
        (``t_end = event.t``), whose input is not stored, the velocity is the
        derivative of the position's interpolant (``O(dt³)``). Where the input jumps
        between samples (sampled links, actuator noise), the error is ``O(dt²)`` there.

        Parameters
        ----------
        t : float or array_like, shape (K,)
            Times in s.

        Returns
        -------
        x, v : ndarray, shape (n, d) for a scalar ``t``, else (K, n, d)
            Positions (m) and velocities (m/s).

        Raises
        ------
        FormsimError
            For a time outside ``[t[0], t_end]`` or not finite, naming ``t``.
        """
        from .errors import FormsimError
        from .integrate.hermite import hermite

        tq = np.asarray(t, dtype=float)
        scalar = tq.ndim == 0
        tq = np.atleast_1d(tq)
        if tq.ndim != 1:
            raise FormsimError("t", f"must be a time or a 1-D array of times, got shape {tq.shape}")
        t0, t_end = float(self.t[0]), self.t_end
        bad = ~((tq >= t0) & (tq <= t_end))  # NaN included
        if bad.any():
            raise FormsimError(
                "t",
                f"({tq[bad][0]:g}) is outside the run, [{t0:g}, {t_end:g}] s; "
                "ask for times within it",
            )
        ts, xs, vs = self.t, self.x, self.v
        ev = self.event
        tail = ev is not None and float(ev.t) > float(ts[-1])
        if tail:  # the event's state closes the last interval
            ts = np.append(ts, float(ev.t))
            xs = np.concatenate([xs, ev.x[None]])
            vs = np.concatenate([vs, ev.v[None]])
        x = hermite(ts, xs, vs, tq)
        v = hermite(self.t, self.v, self.u, np.minimum(tq, float(self.t[-1])))
        if tail:
            after = tq > float(self.t[-1])
            if after.any():
                v[after] = hermite(ts, xs, vs, tq[after], derivative=True)
        return (x[0], v[0]) if scalar else (x, v)

    def to_pandas(self):
        """The run as a wide :class:`pandas.DataFrame`, one row per sample.

        Indexed by ``t`` (s); columns ``x{i}_{axis}`` (m), ``v{i}_{axis}`` (m/s) and
        ``u{i}_{axis}`` (m/s²) for each agent ``i`` (from 0) and axis (``x``, ``y``,
        ``z``), then the per-sample :attr:`series` (``formation_error``, ...,
        ``clearance{k}`` per obstacle ``k``, ``lyapunov``, ``lyapunov_rate``,
        ``inside_zone``). ``df.attrs["units"]`` maps each column to its unit. Needs
        pandas: ``pip install 'formsim[data]'``. See :mod:`formsim.outputs.frames`.
        """
        from .outputs.frames import to_pandas

        return to_pandas(self)

    def to_xarray(self):
        """The run as an :class:`xarray.Dataset` with dims ``(t, agent, axis)``.

        Variables ``x``, ``v``, ``u``, ``u_nominal`` ``(t, agent, axis)``, ``u_terms``
        ``(term, t, agent, axis)``, ``clearance`` ``(t, obstacle)`` and the scalar
        series ``(t,)``, each with ``attrs["units"]``. Needs xarray:
        ``pip install 'formsim[data]'``. See :mod:`formsim.outputs.frames`.
        """
        from .outputs.frames import to_xarray

        return to_xarray(self)

    def to_html(self, path=None):
        """The interactive replay page of this run (:mod:`formsim.outputs.replay`): one
        self-contained HTML file that works offline.

        Parameters
        ----------
        path : str or Path, optional
            Where to write it. Without it the page is returned as a string.

        Returns
        -------
        Path or str
            The path written, or the page.
        """
        from .outputs.replay import replay_html, write_replay

        return replay_html(self) if path is None else write_replay(self, path)

    def _repr_html_(self) -> str:
        """Jupyter shows the replay inline, in an ``<iframe srcdoc>``."""
        from .outputs.replay import iframe_html

        return iframe_html(self)

    def __repr__(self) -> str:
        return (
            f"Result(scenario={getattr(self.scenario, 'name', '?')!r}, "
            f"status={self.status!r}, t_final={self.metrics.get('t_final')}, "
            f"samples={self.t.size})"
        )


@dataclass(frozen=True, eq=False)
class BatchResult:
    """Many runs of one scenario from different initial states.

    Attributes
    ----------
    x_final, v_final : ndarray, shape (B, n, d)
        State at each run's end (its event, if it had one).
    t_final : ndarray, shape (B,)
    status : ndarray of str, shape (B,)
    messages : tuple of str
    metrics : dict
        The keys of :attr:`Result.metrics` as arrays with leading axis ``B``.
        ``None`` in a single run (never converged, not applicable) is NaN here.
        ``claims`` maps ``"C1"``.. to ``{"holds": (B,) bool, "value": (B,) float}``.
    trajectories : tuple of Result or None
        Full results, kept only with ``store="trajectory"`` (subsampled by ``every``).
    """

    x_final: np.ndarray
    v_final: np.ndarray
    t_final: np.ndarray
    status: np.ndarray
    messages: tuple[str, ...]
    metrics: dict
    trajectories: tuple[Result, ...] | None = None

    def __len__(self) -> int:
        return self.status.shape[0]

    @property
    def outcome(self) -> np.ndarray:
        """Each run's outcome (:attr:`Result.outcome`), shape ``(B,)``."""
        from .outcome import classify_many

        m = self.metrics
        return classify_many(self.status, m["claims"]["C1"]["holds"], m["trapped_time"])

"""Gain tuning: search scenario keys with Optuna and keep the study in a database.

A *tuning problem* is a base scenario, a search space over its dotted keys
(``protocol.a=log:0.01:30``), an objective over runs, a statistic over seeded initial
states, and constraints. :func:`evaluate` scores one choice of values; :func:`tune`
drives an Optuna study (TPE by default) whose trials live in an Optuna storage
(an SQLite file in the output directory unless ``storage`` says otherwise), so that a
study can be stopped, resumed, and shared by several processes or machines.

Scoring, per run (one run per initial state):

``convergence_time``
    The run's convergence time (the first time after which formation error and
    velocity disagreement stay within the scenario's tolerances) if it converged by
    ``t_final``; otherwise ``t_final * (2 + log10(r))``, where ``r >= 1`` is the larger
    of ``formation_error / formation_tolerance`` and ``velocity_disagreement /
    velocity_tolerance`` at the run's end, clamped at 1. A converged run scores at most
    ``t_final`` and a failure at least ``2 t_final``, ranked by how far it ended from
    the tolerance.
``formation_error``
    The formation error at the run's end (m).
``control_effort``
    ``∫ ||u||² dt`` (m²/s³), subject to convergence: a trial in which a run does not
    converge is infeasible.
a weighted sum
    ``{"convergence_time": 1, "control_effort": 0.01}``: the per-run sum of the weighted
    scores above.

The trial's value is a statistic of the per-run scores (mean, median, max, or a
quantile). Constraints, each feasible when ``<= 0``: ``events``, the number of runs that
ended on a collision or divergence; ``clearance``, ``min_clearance`` minus the smallest
obstacle clearance ``δ - r`` over all runs (only with ``min_clearance``); and
``convergence``, the number of runs that did not converge (only when control effort is
weighted). The best trial is the feasible completed trial of least value.

Every trial of a study uses the same initial states (sample ``s`` is drawn as grid
point 0, sample ``s`` of :func:`formsim.sweep.initial_state`), so trials differ only in
their gains. See ``docs/tuning.md``.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import json
import math
import os
import signal
import threading
import time
import tomllib
import warnings
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormsimError

__all__ = [
    "ParamSpec",
    "parse_param",
    "parse_objective",
    "Statistic",
    "parse_statistic",
    "TuneProblem",
    "make_problem",
    "Evaluation",
    "evaluate",
    "open_storage",
    "TrialRecord",
    "trial_records",
    "best_record",
    "TuneResult",
    "TuneError",
    "tune",
    "write_outputs",
    "OBJECTIVES",
    "SAMPLERS",
]

OBJECTIVES = ("convergence_time", "formation_error", "control_effort")
SAMPLERS = ("tpe", "random", "qmc")
UNITS = {"convergence_time": "s", "formation_error": "m", "control_effort": "m²/s³"}
DEFINITION_ATTR = "formsim.definition"
FORMAT = 1


class TuneError(RuntimeError):
    """A study could not go on (a worker process failed, the storage went away).

    Every trial finished before the failure is in the storage; rerunning continues.
    """


# -- the search space ----------------------------------------------------------


@dataclass(frozen=True)
class ParamSpec:
    """One searched scenario key.

    ``kind`` is ``"float"`` (``low``..``high``, uniform or ``log``), ``"int"``
    (``low``..``high`` inclusive) or ``"choice"`` (one of ``choices``).
    """

    key: str
    kind: str
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    choices: tuple = ()
    spec: str = ""

    def distribution(self):
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        if self.kind == "float":
            return FloatDistribution(self.low, self.high, log=self.log)
        if self.kind == "int":
            return IntDistribution(self.low, self.high)
        return CategoricalDistribution(list(self.choices))

    def suggest(self, trial):
        if self.kind == "float":
            return trial.suggest_float(self.key, self.low, self.high, log=self.log)
        if self.kind == "int":
            return trial.suggest_int(self.key, self.low, self.high)
        return trial.suggest_categorical(self.key, list(self.choices))

    def text(self) -> str:
        """The spec in ``--param`` syntax."""
        if self.kind == "float":
            return f"{'log:' if self.log else ''}{self.low!r}:{self.high!r}"
        if self.kind == "int":
            return f"int:{self.low}:{self.high}"
        return ",".join(str(c) for c in self.choices)

    def describe(self) -> dict:
        return {
            "key": self.key,
            "kind": self.kind,
            "low": self.low,
            "high": self.high,
            "log": self.log,
            "choices": list(self.choices),
        }


PARAM_HELP = (
    "KEY=log:LO:HI (log-uniform), KEY=LO:HI (uniform), KEY=int:LO:HI (integers, "
    "inclusive) or KEY=V1,V2,... (choices)"
)


def _number(tok: str, label: str, integer: bool = False) -> float | int:
    tok = tok.strip()
    try:
        val = int(tok) if integer else float(tok)
    except ValueError:
        what = "a whole number" if integer else "a number"
        raise FormsimError(label, f"bound {tok!r} is not {what}; write {PARAM_HELP}") from None
    if not math.isfinite(val):
        raise FormsimError(label, f"bound {tok!r} is not finite")
    return val


def _choice(tok: str, label: str):
    tok = tok.strip()
    if not tok:
        raise FormsimError(label, "has an empty choice; write choices as V1,V2,...")
    try:
        val = tomllib.loads(f"v = {tok}")["v"]
    except tomllib.TOMLDecodeError:
        val = tok
    if isinstance(val, float) and not math.isfinite(val):
        raise FormsimError(label, f"choice {tok!r} is not finite")
    if not isinstance(val, bool | int | float | str):
        raise FormsimError(label, f"choice {tok!r} must be a number, true/false or a word")
    return val


def parse_param(text: str | ParamSpec, label: str | None = None) -> ParamSpec:
    """Parse one ``--param KEY=SPEC``.

    ``SPEC`` is ``log:LO:HI`` (log-uniform floats, ``0 < LO < HI``), ``LO:HI`` (uniform
    floats), ``int:LO:HI`` (integers, inclusive) or ``V1,V2,...`` (at least two choices:
    numbers, ``true``/``false`` or words such as kernel names).
    """
    if isinstance(text, ParamSpec):
        return text
    label = label or f"--param {text}"
    key, sep, spec = str(text).partition("=")
    key, spec = key.strip(), spec.strip()
    if not sep or not key:
        raise FormsimError(
            label, f"must look like KEY=SPEC, e.g. protocol.a=log:0.01:30; SPEC is {PARAM_HELP}"
        )
    if not spec:
        raise FormsimError(label, f"has no range; write {PARAM_HELP}")
    if ":" in spec:
        parts = [p.strip() for p in spec.split(":")]
        head = parts[0].lower()
        if head in ("log", "int"):
            parts = parts[1:]
        if len(parts) != 2:
            raise FormsimError(label, f"malformed range {spec!r}; write {PARAM_HELP}")
        integer = head == "int"
        lo, hi = (_number(p, label, integer) for p in parts)
        if not lo < hi:
            raise FormsimError(
                label, f"lower bound ({lo:g}) must be below the upper bound ({hi:g})"
            )
        if head == "log" and lo <= 0:
            raise FormsimError(
                label,
                f"log range bounds ({lo:g}, {hi:g}) must be positive; "
                "use LO:HI for a linear range through zero",
            )
        kind = "int" if integer else "float"
        return ParamSpec(key, kind, lo, hi, log=head == "log", spec=spec)
    if "," not in spec:
        raise FormsimError(
            label,
            f"{spec!r} is a single value, not a search space; fix it "
            "with --set KEY=VALUE, or search with " + PARAM_HELP,
        )
    choices = tuple(_choice(t, label) for t in spec.split(","))
    if len(set(map(repr, choices))) != len(choices):
        raise FormsimError(label, "repeats a choice; list each value once")
    return ParamSpec(key, "choice", choices=choices, spec=spec)


def _values_to_try(p: ParamSpec) -> list:
    if p.kind == "choice":
        return list(p.choices)
    return [p.low, p.high]


# -- objective and statistic -----------------------------------------------------


def parse_objective(obj: str | Mapping) -> dict[str, float]:
    """Objective weights: ``"convergence_time"`` -> ``{"convergence_time": 1.0}``, or a
    weighted sum ``"convergence_time=1,control_effort=0.01"`` (or a mapping)."""
    label = "--objective"
    if isinstance(obj, Mapping):
        items = list(obj.items())
    else:
        text = str(obj).strip()
        if not text:
            raise FormsimError(label, f"is empty; choose one of {', '.join(OBJECTIVES)}")
        items = []
        for part in text.split(","):
            name, sep, w = part.partition("=")
            if sep:
                try:
                    weight = float(w)
                except ValueError:
                    raise FormsimError(
                        label,
                        f"weight {w.strip()!r} of {name.strip()!r} is "
                        "not a number; write NAME=WEIGHT,...",
                    ) from None
            else:
                weight = 1.0
            items.append((name.strip(), weight))
    weights: dict[str, float] = {}
    for name, w in items:
        if name not in OBJECTIVES:
            raise FormsimError(
                label,
                f"unknown objective {name!r}; choose from "
                f"{', '.join(OBJECTIVES)}, or a weighted sum such as "
                "convergence_time=1,control_effort=0.01",
            )
        if name in weights:
            raise FormsimError(label, f"names {name!r} twice; give each objective once")
        if isinstance(w, bool) or not isinstance(w, int | float) or not math.isfinite(w) or w < 0:
            raise FormsimError(label, f"weight of {name!r} ({w!r}) must be a finite number >= 0")
        weights[name] = float(w)
    if not any(w > 0 for w in weights.values()):
        raise FormsimError(label, "every weight is zero; give at least one positive weight")
    return weights


def _objective_label(weights: Mapping[str, float]) -> str:
    if len(weights) == 1 and next(iter(weights.values())) == 1.0:
        return next(iter(weights))
    return " + ".join(f"{w:g}·{k}" for k, w in weights.items())


@dataclass(frozen=True)
class Statistic:
    """How a trial's per-run scores become its value: ``mean``, ``median``, ``max``
    (worst case) or ``quantile`` ``q``."""

    kind: str
    q: float | None = None

    def __call__(self, scores: np.ndarray) -> float:
        if self.kind == "mean":
            return float(np.mean(scores))
        if self.kind == "median":
            return float(np.median(scores))
        if self.kind == "max":
            return float(np.max(scores))
        return float(np.quantile(scores, self.q))

    def text(self) -> str:
        return f"quantile:{self.q!r}" if self.kind == "quantile" else self.kind


def parse_statistic(text: str | Statistic | None) -> Statistic:
    """``mean`` (default), ``median``, ``max`` (or ``worst``), or ``quantile:Q``, 0 <= Q <= 1."""
    if isinstance(text, Statistic):
        return text
    label = "--statistic"
    s = "mean" if text is None else str(text).strip().lower()
    if s == "worst":
        s = "max"
    if s in ("mean", "median", "max"):
        return Statistic(s)
    head, sep, q = s.partition(":")
    if head == "quantile" and sep:
        try:
            qv = float(q)
        except ValueError:
            qv = float("nan")
        if not 0.0 <= qv <= 1.0:
            raise FormsimError(
                label, f"quantile {q!r} must be a number in [0, 1], e.g. quantile:0.9"
            )
        return Statistic("quantile", qv)
    raise FormsimError(
        label, f"unknown statistic {text!r}; use mean, median, max (worst case) or quantile:Q"
    )


# -- the problem ----------------------------------------------------------------


@dataclass(eq=False)
class TuneProblem:
    """A validated tuning problem (see :func:`make_problem`)."""

    source: str
    base: dict
    scenario: Any = field(repr=False)
    params: list[ParamSpec] = field(default_factory=list)
    weights: dict[str, float] = field(default_factory=dict)
    statistic: Statistic = field(default_factory=lambda: Statistic("mean"))
    samples: int | None = None
    seed: int = 0
    init: Any = None
    min_clearance: float | None = None

    @property
    def constraint_names(self) -> list[str]:
        names = ["events"]
        if self.min_clearance is not None:
            names.append("clearance")
        if self.weights.get("control_effort", 0.0) > 0:
            names.append("convergence")
        return names

    @property
    def runs_per_trial(self) -> int:
        return self.samples or 1

    @property
    def objective_label(self) -> str:
        return _objective_label(self.weights)

    def scenario_sha256(self) -> str:
        from .sweep import _jsonable

        canon = json.dumps(self.base, sort_keys=True, default=_jsonable)
        return hashlib.sha256(canon.encode()).hexdigest()

    def definition(self) -> dict:
        """What every trial of a study must share (JSON data, stored with the study)."""
        return {
            "format": FORMAT,
            "scenario_sha256": self.scenario_sha256(),
            "params": [p.describe() for p in self.params],
            "objective": self.weights,
            "statistic": self.statistic.text(),
            "samples": self.samples,
            # Without samples the seed only seeds the sampler: a resumed study may
            # use another.
            "seed": self.seed if self.samples else None,
            "init": None if self.init is None else self.init.text(),
            "min_clearance": self.min_clearance,
            "constraints": self.constraint_names,
        }

    def scenario_for(self, values: Mapping[str, Any]):
        """The scenario with ``values`` (``{key: value}``) applied to the base data."""
        from .sweep import _build

        return _build(self.base, values, self.source)

    def data_for(self, values: Mapping[str, Any]) -> dict:
        """The scenario's TOML data with ``values`` applied."""
        return self.scenario_for(values).to_dict()


def _whole(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise FormsimError(name, f"({value!r}) must be a whole number >= {minimum}")
    return int(value)


def make_problem(
    scenario,
    params: Sequence,
    *,
    objective="convergence_time",
    statistic=None,
    samples: int | None = None,
    seed: int | None = None,
    init=None,
    min_clearance: float | None = None,
    sets: Mapping | None = None,
) -> TuneProblem:
    """Validate a tuning problem.

    Parameters
    ----------
    scenario : str, Path or Scenario
        A built-in name, a ``.toml`` path, or a :class:`~formsim.Scenario`.
    params : sequence of str or ParamSpec
        The search space, e.g. ``["protocol.a=log:0.01:30", "protocol.beta=log:0.1:100"]``
        (see :func:`parse_param`).
    objective : str or mapping
        See :func:`parse_objective`.
    statistic : str, optional
        See :func:`parse_statistic`; default ``"mean"``.
    samples : int, optional
        Seeded random initial states per trial, run as one batch. Default: one run
        from the scenario's own state.
    seed : int, optional
        Seeds the initial states (with ``samples``) and the sampler (default 0).
    init : str, optional
        The initial-state distribution, as ``formsim sweep --init`` (default
        ``perturb:0.5:0.1``); needs ``samples``.
    min_clearance : float, optional
        Required smallest obstacle clearance ``δ - r`` (m) over every run.
    sets : mapping, optional
        Dotted-key overrides applied first, as ``--set``.

    Raises
    ------
    FormsimError
        Any bad input, naming the option.
    """
    from .sweep import _build, parse_init, scenario_data

    specs = [parse_param(p) for p in params]
    if not specs:
        raise FormsimError(
            "--param", "give at least one search space, e.g. --param protocol.a=log:0.01:30"
        )
    seen: set[str] = set()
    for p in specs:
        if p.key in seen:
            raise FormsimError(
                f"--param {p.key}={p.spec}",
                f"the key {p.key!r} is searched twice; give each key once",
            )
        seen.add(p.key)
    weights = parse_objective(objective)
    stat = parse_statistic(statistic)
    if samples is not None:
        samples = _whole("--samples", samples, 1)
    else:
        if init is not None:
            raise FormsimError("--init", "draws random initial states, so it needs --samples M")
        if stat.kind != "mean":
            raise FormsimError(
                "--statistic", "summarises several initial states, so it needs --samples M"
            )
    seed = 0 if seed is None else _whole("--seed", seed, 0)
    init_spec = parse_init(init) if samples is not None else None
    sets = dict(sets or {})
    for p in specs:
        if p.key in sets:
            raise FormsimError(
                f"--param {p.key}={p.spec}", f"{p.key!r} is also fixed with --set; drop one"
            )
    base, source = scenario_data(scenario, sets)
    sc = _build(base, {}, source)
    # Each bound on its own, so that an error names the --param that caused it.
    for p in specs:
        for v in _values_to_try(p):
            try:
                _build(base, {p.key: v}, source)
            except FormsimError as exc:
                raise FormsimError(
                    f"--param {p.key}={p.spec}", str(FormsimError(exc.field, exc.reason))
                ) from None
    if min_clearance is not None:
        if (
            isinstance(min_clearance, bool)
            or not isinstance(min_clearance, int | float)
            or not math.isfinite(min_clearance)
            or min_clearance < 0
        ):
            raise FormsimError(
                "--min-clearance", f"({min_clearance!r}) must be a finite distance >= 0 (m)"
            )
        if not sc.obstacles:
            raise FormsimError(
                "--min-clearance",
                f"the scenario {sc.name!r} has no obstacles; drop --min-clearance",
            )
        min_clearance = float(min_clearance)
    return TuneProblem(
        source, base, sc, specs, weights, stat, samples, seed, init_spec, min_clearance
    )


# -- scoring ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Evaluation:
    """The score of one choice of values.

    Attributes
    ----------
    value : float
        The trial's value (the statistic of ``scores``); lower is better.
    constraints : tuple of float
        In the order of :attr:`TuneProblem.constraint_names`; feasible when all ``<= 0``.
    scores : ndarray, shape (M,)
        Each run's weighted score.
    status : ndarray of str, shape (M,)
    convergence_time : ndarray, shape (M,)
        NaN where a run did not converge.
    formation_error, velocity_disagreement, control_effort : ndarray, shape (M,)
    min_clearance : ndarray, shape (M,)
        Smallest ``δ - r`` over time, agents and obstacles (NaN without obstacles).
    """

    value: float
    constraints: tuple[float, ...]
    scores: np.ndarray
    status: np.ndarray
    convergence_time: np.ndarray
    formation_error: np.ndarray
    velocity_disagreement: np.ndarray
    control_effort: np.ndarray
    min_clearance: np.ndarray

    @property
    def feasible(self) -> bool:
        return all(c <= 0 for c in self.constraints)

    @property
    def converged(self) -> np.ndarray:
        return (self.status == "ok") & np.isfinite(self.convergence_time)

    def attrs(self) -> dict:
        """A JSON summary, stored with each trial."""

        def stat(a):
            a = a[np.isfinite(a)]
            if not a.size:
                return None
            return {"mean": float(a.mean()), "min": float(a.min()), "max": float(a.max())}

        st = self.status.tolist()
        return {
            "runs": int(self.status.size),
            "converged": int(self.converged.sum()),
            "collisions": st.count("collision"),
            "diverged": st.count("diverged"),
            "convergence_time": stat(self.convergence_time),
            "formation_error": stat(self.formation_error),
            "velocity_disagreement": stat(self.velocity_disagreement),
            "control_effort": stat(self.control_effort),
            "min_clearance": None
            if not np.isfinite(self.min_clearance).any()
            else float(np.nanmin(self.min_clearance)),
            "score": stat(self.scores),
        }


def _initial_states(problem: TuneProblem, scenario) -> tuple[np.ndarray, np.ndarray]:
    from .sweep import initial_state

    if problem.samples is None:
        return scenario.positions[None], scenario.velocities[None]
    states = [
        initial_state(scenario, problem.init, problem.seed, 0, s) for s in range(problem.samples)
    ]
    return np.stack([s[0] for s in states]), np.stack([s[1] for s in states])


def failure_score(
    t_final: float,
    formation_error,
    velocity_disagreement,
    formation_tolerance: float,
    velocity_tolerance: float,
):
    """``t_final * (2 + log10(max(1, e_f / tol_f, e_v / tol_v)))``: the convergence-time
    score of a run that did not converge by ``t_final``."""
    r = np.maximum(
        np.asarray(formation_error, float) / formation_tolerance,
        np.asarray(velocity_disagreement, float) / velocity_tolerance,
    )
    return t_final * (2.0 + np.log10(np.maximum(r, 1.0)))


def evaluate(problem: TuneProblem, values: Mapping[str, Any]) -> Evaluation:
    """Score ``values`` (``{key: value}`` for every searched key).

    Runs the scenario with ``values`` applied from every initial state of the problem as
    one :func:`formsim.simulate_batch` call, and scores it as the module docstring says.
    """
    from ..simulate import simulate_batch

    sc = problem.scenario_for(values)
    x0, v0 = _initial_states(problem, sc)
    br = simulate_batch(sc, x0, v0)
    m = br.metrics
    status = np.asarray(br.status).astype(str)
    conv = np.asarray(m["convergence_time"], dtype=float)
    ef = np.asarray(m["formation_error"], dtype=float)
    ev = np.asarray(m["velocity_disagreement"], dtype=float)
    effort = np.asarray(m["control_effort"], dtype=float)
    clear = np.asarray(m["min_obstacle_clearance"], dtype=float)
    if clear.ndim == 2 and clear.shape[1]:
        clear = clear.min(axis=1)
    else:
        clear = np.full(status.size, np.nan)
    converged = (status == "ok") & np.isfinite(conv)
    t_final = sc.time.t_final
    parts = {
        "convergence_time": np.where(
            converged,
            np.nan_to_num(conv),
            failure_score(t_final, ef, ev, sc.formation_tolerance, sc.velocity_tolerance),
        ),
        "formation_error": ef,
        "control_effort": effort,
    }
    scores = np.zeros(status.size)
    for name, w in problem.weights.items():
        if w > 0:
            scores = scores + w * parts[name]
    if not np.all(np.isfinite(scores)):
        bad = int(np.flatnonzero(~np.isfinite(scores))[0])
        raise FormsimError(
            "--objective", f"run {bad} scored {scores[bad]!r} (not finite): {br.messages[bad]}"
        )
    cons = []
    for name in problem.constraint_names:
        if name == "events":
            cons.append(float(np.sum(status != "ok")))
        elif name == "clearance":
            cons.append(float(problem.min_clearance - np.nanmin(clear)))
        else:
            cons.append(float(np.sum(~converged)))
    return Evaluation(
        problem.statistic(scores), tuple(cons), scores, status, conv, ef, ev, effort, clear
    )


# -- storage ---------------------------------------------------------------------------


def _sqlite_connect(path: str):
    """An SQLite connection for the study file: wait up to 60 s for a lock (SQLite's
    default is 5 s), and write-ahead logging, so that readers (every trial reads the
    study) do not block the writer and a commit needs no fsync of the main file."""
    import sqlite3

    con = sqlite3.connect(path, timeout=60.0, check_same_thread=False)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=NORMAL")
    return con


def _sqlite_path(url: str) -> Path | None:
    prefix = "sqlite:///"
    return Path(url[len(prefix) :]) if url.startswith(prefix) else None


def storage_url(storage: str | None, out: Path) -> str:
    """The storage spec to use: ``storage`` or ``sqlite:///OUT/study.db``."""
    if storage is None:
        return f"sqlite:///{(Path(out) / 'study.db').resolve()}"
    s = str(storage).strip()
    if s.startswith("journal:") or "://" in s:
        return s
    raise FormsimError(
        "--storage",
        f"{s!r} is not a storage URL; use an SQLAlchemy URL "
        "such as sqlite:///study.db or postgresql://user:pass@host/db, or "
        "journal:PATH for an Optuna journal file",
    )


def open_storage(spec: str):
    """An Optuna storage from a spec: an SQLAlchemy URL (``sqlite:///path``,
    ``postgresql://...``, ``mysql+pymysql://...``) or ``journal:PATH``.

    RDB storages get a heartbeat, so that a trial whose process was killed is marked
    failed when the study next runs. SQLite files are opened by :func:`_sqlite_connect`
    (60 s lock timeout, write-ahead logging).
    """
    import optuna

    label = "--storage"
    if spec.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        path = Path(spec[len("journal:") :]).expanduser()
        if not str(path) or path.is_dir():
            raise FormsimError(label, f"journal:{path} must name a file, e.g. journal:study.log")
        path.parent.mkdir(parents=True, exist_ok=True)
        return JournalStorage(JournalFileBackend(str(path)))
    kwargs: dict[str, Any] = {"heartbeat_interval": 10, "grace_period": 30}
    sqlite = _sqlite_path(spec)
    if sqlite is not None:
        if sqlite.is_dir():
            raise FormsimError(
                label, f"{sqlite} is a directory; name a file, e.g. sqlite:///out/study.db"
            )
        sqlite.parent.mkdir(parents=True, exist_ok=True)
        kwargs["engine_kwargs"] = {"creator": functools.partial(_sqlite_connect, str(sqlite))}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.storages.RDBStorage(spec, **kwargs)
    except ImportError as exc:
        raise FormsimError(
            label,
            f"cannot open {spec}: {exc.__class__.__name__}: {exc}; "
            "install the driver for this URL (pip install 'psycopg[binary]' for "
            "postgresql://, pymysql for mysql+pymysql://)",
        ) from None
    except Exception as exc:  # noqa: BLE001 - SQLAlchemy raises many kinds
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise FormsimError(
            label,
            f"cannot open {spec}: {exc.__class__.__name__}: "
            f"{first[:200]}; check the URL and that the database is up",
        ) from None


def _open_study(problem: TuneProblem, storage, name: str, spec: str):
    import optuna

    definition = problem.definition()
    try:
        study = optuna.create_study(
            storage=storage, study_name=name, direction="minimize", load_if_exists=True
        )
    except ValueError as exc:  # a multi-objective or maximising study of that name
        raise FormsimError(
            "--study",
            f"{name!r} in {spec} is not a tuning study ({exc}); choose another --study name",
        ) from None
    if study.direction != optuna.study.StudyDirection.MINIMIZE:
        raise FormsimError("--study", f"{name!r} in {spec} maximises; choose another --study name")
    have = study.user_attrs.get(DEFINITION_ATTR)
    if have is None:
        if study.trials:
            raise FormsimError(
                "--study",
                f"{name!r} in {spec} already holds "
                f"{len(study.trials)} trials not made by formsim tune; "
                "choose another --study name",
            )
        study.set_user_attr(DEFINITION_ATTR, definition)
        study.set_user_attr("formsim.source", problem.source)
    elif have != json.loads(json.dumps(definition)):
        diff = [k for k in definition if have.get(k) != json.loads(json.dumps(definition[k]))]
        raise FormsimError(
            "--study",
            f"{name!r} in {spec} was made for another tuning "
            f"problem (it differs in: {', '.join(diff) or 'format'}); rerun "
            "with the same scenario and options to continue it, or choose "
            "a new --study name",
        )
    return study


def _sampler(kind: str, seed: int, problem: TuneProblem):
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        if kind == "tpe":
            # Constraints reach TPE through Trial.set_constraint (optuna >= 5).
            return optuna.samplers.TPESampler(seed=seed, multivariate=True, constant_liar=True)
        if kind == "random":
            return optuna.samplers.RandomSampler(seed=seed)
        if kind == "qmc":
            # QMC points are indexed by trial number, so every worker shares one sequence.
            return optuna.samplers.QMCSampler(seed=problem.seed, warn_independent_sampling=False)
    raise FormsimError("--sampler", f"unknown sampler {kind!r}; choose from {', '.join(SAMPLERS)}")


def _sampler_seed(seed: int, n_before: int, worker: int) -> int:
    # A fresh seed per invocation and worker: a resumed study must not replay the
    # random start-up points of its first run, nor two workers propose the same ones.
    return int(np.random.SeedSequence((seed, n_before, worker)).generate_state(1)[0])


def _objective(problem: TuneProblem) -> Callable:
    def objective(trial) -> float:
        values = {p.key: p.suggest(trial) for p in problem.params}
        try:
            ev = evaluate(problem, values)
        except FormsimError as exc:
            trial.set_user_attr("error", str(exc))
            raise
        trial.set_user_attr("formsim", ev.attrs())
        for cname, c in zip(problem.constraint_names, ev.constraints, strict=True):
            trial.set_constraint(cname, c)
        return ev.value

    return objective


@contextmanager
def _stop_on(signum: int, study, first_only: bool = True):
    """While the block runs, signal ``signum`` stops ``study`` after its running trial.

    A second ``signum`` raises KeyboardInterrupt at once (``first_only``). Not installed
    off the main thread, where Python cannot take signals.
    """
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def handler(sig, frame):
        if got and first_only:
            raise KeyboardInterrupt
        got.append(sig)
        study.stop()

    old = signal.signal(signum, handler)
    try:
        yield got
    finally:
        signal.signal(signum, old)


def _optimize(
    problem,
    spec,
    name,
    sampler_kind,
    seed,
    n_trials,
    callbacks=(),
    stop_signal: int = signal.SIGINT,
) -> bool:
    """Run ``n_trials`` trials in this process; True if a stop signal cut them short."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    storage = open_storage(spec)
    study = optuna.load_study(
        study_name=name, storage=storage, sampler=_sampler(sampler_kind, seed, problem)
    )
    # Ctrl-C lets the running trial finish, so that no trial is left RUNNING in the
    # storage (Optuna marks a trial FAIL only if the interrupt lands inside it).
    with _stop_on(stop_signal, study) as got:
        study.optimize(
            _objective(problem),
            n_trials=n_trials,
            catch=(FormsimError,),
            callbacks=list(callbacks),
            gc_after_trial=False,
        )
    return bool(got)


# -- records -----------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialRecord:
    """One trial as formsim reads it from the storage."""

    number: int
    state: str
    value: float | None
    params: dict
    feasible: bool
    constraints: tuple[float, ...]
    attrs: dict
    error: str | None
    started: str | None
    duration_s: float | None

    @property
    def converged_all(self) -> bool:
        a = self.attrs
        return bool(a) and a.get("converged") == a.get("runs")


def trial_records(study, constraint_names: Sequence[str] | None = None) -> list[TrialRecord]:
    """Every trial of ``study``, in trial-number order; constraints in the order of
    ``constraint_names`` (default: as stored)."""
    out = []
    for t in study.get_trials(deepcopy=False):
        names = t.constraints if constraint_names is None else constraint_names
        cons = tuple(float(t.constraints[n]) for n in names if n in t.constraints)
        complete = t.state.name == "COMPLETE"
        dur = None
        if t.datetime_start is not None and t.datetime_complete is not None:
            dur = (t.datetime_complete - t.datetime_start).total_seconds()
        out.append(
            TrialRecord(
                t.number,
                t.state.name,
                t.value if complete else None,
                dict(t.params),
                complete and all(c <= 0 for c in cons),
                cons,
                dict(t.user_attrs.get("formsim", {})),
                t.user_attrs.get("error"),
                None
                if t.datetime_start is None
                else t.datetime_start.isoformat(timespec="seconds"),
                dur,
            )
        )
    return sorted(out, key=lambda r: r.number)


def best_record(records: Sequence[TrialRecord]) -> TrialRecord | None:
    """The feasible completed trial of least value (the earliest on a tie), or None."""
    ok = [r for r in records if r.feasible and r.value is not None]
    return min(ok, key=lambda r: (r.value, r.number)) if ok else None


# -- the driver ----------------------------------------------------------------------------


@dataclass
class TuneResult:
    """What :func:`tune` did and found.

    Attributes
    ----------
    study : optuna.study.Study
    problem : TuneProblem
    records : list of TrialRecord
        Every trial in the study, including those of earlier runs and other workers.
    best : TrialRecord or None
        The best feasible trial (None if no trial is feasible).
    n_before, n_after : int
        Trials in the study before and after this call.
    storage : str
        The storage spec (URL or ``journal:PATH``).
    files : list of Path
        The outputs written.
    wall_s : float
        Seconds spent running trials in this call.
    interrupted : bool
    """

    study: Any
    problem: TuneProblem
    records: list[TrialRecord]
    best: TrialRecord | None
    n_before: int
    n_after: int
    storage: str
    files: list[Path]
    wall_s: float
    interrupted: bool = False


def tune(
    scenario,
    params: Sequence,
    *,
    objective="convergence_time",
    trials: int = 50,
    samples: int | None = None,
    seed: int | None = None,
    init=None,
    statistic=None,
    min_clearance: float | None = None,
    sets: Mapping | None = None,
    storage: str | None = None,
    study: str | None = None,
    workers: int = 1,
    sampler: str = "tpe",
    out="formsim-tune",
    progress: bool = False,
    plots: bool = True,
) -> TuneResult:
    """Search gains with Optuna and write ``best.toml``, ``trials.csv`` and figures to ``out``.

    Parameters
    ----------
    scenario, params, objective, statistic, samples, seed, init, min_clearance, sets
        The problem; see :func:`make_problem`.
    trials : int
        Trials to add in this call (0 only rewrites the outputs of an existing study).
    storage : str, optional
        An SQLAlchemy URL or ``journal:PATH`` (see :func:`open_storage`). Default:
        ``sqlite:///OUT/study.db``.
    study : str, optional
        The study's name in the storage (default: the scenario's name). A study that
        exists continues, if it was made for the same problem.
    workers : int
        Processes running trials at once; they share the storage.
    sampler : {"tpe", "random", "qmc"}
    out : path
        Output directory.
    progress : bool
        Show a progress bar on stderr.
    plots : bool
        Write ``history.png`` and ``slice.png``.

    Returns
    -------
    TuneResult

    Raises
    ------
    FormsimError
        Bad input, an unusable storage, or a study made for another problem.
    TuneError
        A worker process failed; the finished trials are kept.
    KeyboardInterrupt
        After a Ctrl-C (SIGINT), once the running trials have finished and the outputs
        are written; ``args[0]`` is the :class:`TuneResult`. A second Ctrl-C abandons
        the running trials (they stay RUNNING in the storage until the heartbeat of an
        RDB storage marks them failed, 30 s after their last beat).
    """
    problem = make_problem(
        scenario,
        params,
        objective=objective,
        statistic=statistic,
        samples=samples,
        seed=seed,
        init=init,
        min_clearance=min_clearance,
        sets=sets,
    )
    trials = _whole("--trials", trials, 0)
    workers = _whole("--workers", workers, 1)
    if sampler not in SAMPLERS:
        raise FormsimError(
            "--sampler", f"unknown sampler {sampler!r}; choose from {', '.join(SAMPLERS)}"
        )
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FormsimError("--out", f"{out} is a file; give a directory")
    spec = storage_url(storage, out)
    name = study or problem.scenario.name or "formsim"
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    st = open_storage(spec)
    the_study = _open_study(problem, st, name, spec)
    out.mkdir(parents=True, exist_ok=True)
    n_before = len(the_study.trials)
    t0 = time.perf_counter()
    interrupted = False
    error: BaseException | None = None
    try:
        if trials and workers == 1:
            interrupted = _run_here(problem, spec, name, sampler, n_before, trials, progress)
        elif trials:
            interrupted = _run_workers(
                problem, spec, name, sampler, n_before, trials, workers, progress, the_study
            )
    except KeyboardInterrupt:
        interrupted = True
    except TuneError as exc:
        error = exc
    wall = time.perf_counter() - t0
    the_study = optuna.load_study(study_name=name, storage=st)
    records = trial_records(the_study, problem.constraint_names)
    best = best_record(records)
    files = write_outputs(the_study, problem, records, best, out, spec, plots=plots)
    result = TuneResult(
        the_study, problem, records, best, n_before, len(records), spec, files, wall, interrupted
    )
    if error is not None:
        raise error
    if interrupted:
        raise KeyboardInterrupt(result)
    return result


def _bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total, desc="tuning", unit="trial", disable=not enabled, leave=False, delay=0.5
    )


def _run_here(problem, spec, name, sampler, n_before, trials, progress) -> bool:
    bar = _bar(trials, progress)

    def tick(study, trial):
        bar.update(1)

    try:
        return _optimize(
            problem,
            spec,
            name,
            sampler,
            _sampler_seed(problem.seed, n_before, 0),
            trials,
            callbacks=[tick],
        )
    finally:
        bar.close()


def _run_workers(problem, spec, name, sampler, n_before, trials, workers, progress, study) -> bool:
    """Run the trials in ``workers`` processes; True if stopped by Ctrl-C.

    Each worker is ``python -m formsim.studies.tune_worker PAYLOAD``, a fresh interpreter that
    loads the pickled problem: unlike multiprocessing's spawn, it never re-imports the
    caller's ``__main__``, so ``tune(workers=K)`` works from a script without a
    ``__main__`` guard, from stdin and from Jupyter alike.
    """
    import pickle
    import subprocess
    import sys
    import tempfile

    shares = [trials // workers + (i < trials % workers) for i in range(workers)]
    shares = [s for s in shares if s]
    threads = max(1, (os.cpu_count() or 1) // len(shares))
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
    pkg_root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, env.get("PYTHONPATH")) if p)
    bar = _bar(trials, progress)
    stopping: list[int] = []
    procs: list = []

    def forward(sig, frame):
        if stopping:  # a second Ctrl-C: abandon the running trials
            raise KeyboardInterrupt
        stopping.append(sig)
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGUSR1)

    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, forward) if main else None
    with tempfile.TemporaryDirectory(prefix="formsim-tune-") as tmp:
        try:
            logs = []
            for i, n in enumerate(shares):
                payload = Path(tmp) / f"worker-{i}.pkl"
                seed = _sampler_seed(problem.seed, n_before, i)
                payload.write_bytes(pickle.dumps((problem, spec, name, sampler, seed, n)))
                log = open(Path(tmp) / f"worker-{i}.err", "w+b")  # noqa: SIM115
                logs.append(log)
                procs.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "formsim.studies.tune_worker", str(payload)],
                        stdin=subprocess.DEVNULL,
                        stdout=subprocess.DEVNULL,
                        stderr=log,
                        env=env,
                    )
                )
            while any(p.poll() is None for p in procs):
                time.sleep(0.5)
                if progress:
                    n = len(study.get_trials(deepcopy=False)) - n_before
                    bar.update(max(0, min(trials, n) - bar.n))
                for i, p in enumerate(procs):
                    if p.poll() not in (None, 0):
                        raise TuneError(
                            f"worker {i} failed (exit {p.returncode}): "
                            f"{_last_line(logs[i])}; the finished trials are "
                            "kept, rerun to continue"
                        )
        except BaseException:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                p.wait()
            raise
        finally:
            if main:
                signal.signal(signal.SIGINT, old)
            bar.close()
            for log in logs:
                log.close()
    return bool(stopping)


def _last_line(log) -> str:
    log.flush()
    log.seek(0)
    lines = [ln for ln in log.read().decode("utf-8", "replace").splitlines() if ln.strip()]
    return lines[-1].strip() if lines else "no message"


# -- outputs ----------------------------------------------------------------------------------


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def best_description(problem: TuneProblem, best: TrialRecord, study_name: str) -> str:
    sc = problem.scenario
    gains = ", ".join(f"{k} = {v!r}" for k, v in best.params.items())
    runs = best.attrs.get("runs", 1)
    over = (
        f"over {runs} seeded initial states ({problem.statistic.text()}, init "
        f"{problem.init.text()}, seed {problem.seed})"
        if problem.samples
        else "from the scenario's own initial state"
    )
    return (
        f"{sc.description.strip()} Tuned by formsim tune (study {study_name!r}, "
        f"trial {best.number}): {gains}; objective {problem.objective_label} = "
        f"{best.value:.6g} {over}; converged in {best.attrs.get('converged')}/{runs} "
        "runs."
    ).strip()


def _columns(problem: TuneProblem) -> list[str]:
    cols = [
        "number",
        "state",
        "value",
        "feasible",
        *(p.key for p in problem.params),
        "runs",
        "converged",
        "collisions",
        "diverged",
    ]
    for k in ("convergence_time", "formation_error", "velocity_disagreement", "control_effort"):
        cols += [f"{k}_mean", f"{k}_max"]
    cols += [
        "min_clearance",
        *(f"constraint_{c}" for c in problem.constraint_names),
        "started",
        "duration_s",
        "error",
    ]
    return cols


def _row(r: TrialRecord, problem: TuneProblem) -> dict:
    row: dict[str, Any] = {
        "number": r.number,
        "state": r.state,
        "value": r.value,
        "feasible": r.feasible,
    }
    for p in problem.params:
        row[p.key] = r.params.get(p.key)
    a = r.attrs
    for k in ("runs", "converged", "collisions", "diverged"):
        row[k] = a.get(k)
    for k in ("convergence_time", "formation_error", "velocity_disagreement", "control_effort"):
        s = a.get(k) or {}
        row[f"{k}_mean"], row[f"{k}_max"] = s.get("mean"), s.get("max")
    row["min_clearance"] = a.get("min_clearance")
    for name, c in zip(problem.constraint_names, r.constraints, strict=False):
        row[f"constraint_{name}"] = c
    row["started"], row["duration_s"], row["error"] = r.started, r.duration_s, r.error
    return row


def write_outputs(
    study,
    problem: TuneProblem,
    records: Sequence[TrialRecord],
    best: TrialRecord | None,
    out,
    spec: str,
    *,
    plots: bool = True,
) -> list[Path]:
    """Write ``best.toml`` (if a trial is feasible), ``trials.csv``, ``summary.md`` and,
    with ``plots``, ``history.png`` and ``slice.png`` into ``out``."""
    from .sweep import _atomic_write

    out = Path(out)
    files = []
    if best is not None:
        sc = problem.scenario_for(best.params)
        sc = replace(sc, description=best_description(problem, best, study.study_name))
        text = sc.to_toml()
        _atomic_write(out / "best.toml", lambda f: f.write(text.encode()))
        files.append(out / "best.toml")
    else:
        (out / "best.toml").unlink(missing_ok=True)
    cols = _columns(problem)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow(
            {
                k: ("" if v is None else (repr(v) if isinstance(v, float) else v))
                for k, v in _row(r, problem).items()
            }
        )
    data = buf.getvalue().encode()
    _atomic_write(out / "trials.csv", lambda f: f.write(data))
    files.append(out / "trials.csv")
    if plots:
        from ..outputs.plotting import tuning_history, tuning_slice

        done = [r for r in records if r.value is not None]
        if done:
            for fname, draw in (("history.png", tuning_history), ("slice.png", tuning_slice)):
                fig = draw(problem, done, best, study.study_name)
                _atomic_write(out / fname, lambda f, fig=fig: fig.savefig(f, format="png", dpi=110))
                files.append(out / fname)
    text = "\n".join(summary_lines(problem, records, best, study.study_name, spec)) + "\n"
    _atomic_write(out / "summary.md", lambda f: f.write(text.encode()))
    files.append(out / "summary.md")
    return files


def at_bounds(problem: TuneProblem, best: TrialRecord | None, share: float = 0.02) -> list[str]:
    """Messages for searched keys whose best value lies within ``share`` of its range's
    ends (measured in log space for log ranges): the optimum may lie outside."""
    if best is None:
        return []
    out = []
    for p in problem.params:
        if p.kind == "choice" or p.key not in best.params:
            continue
        v = best.params[p.key]
        lo, hi, x = (np.log(p.low), np.log(p.high), np.log(v)) if p.log else (p.low, p.high, v)
        frac = (x - lo) / (hi - lo)
        if frac <= share or frac >= 1 - share:
            end = "lower" if frac <= share else "upper"
            out.append(
                f"the best {p.key} ({v:.4g}) is at the {end} end of its range "
                f"{p.text()}; the optimum may lie outside it, so widen the range"
            )
    return out


def top_table(problem: TuneProblem, records: Sequence[TrialRecord], k: int = 5) -> list[str]:
    """A markdown table of the ``k`` best feasible trials."""
    ok = sorted(
        (r for r in records if r.feasible and r.value is not None),
        key=lambda r: (r.value, r.number),
    )[:k]
    head = [
        "rank",
        "trial",
        "value",
        *(p.key for p in problem.params),
        "converged",
        "conv. time mean (s)",
        "formation error mean (m)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, r in enumerate(ok, 1):
        a = r.attrs
        cells = [
            i,
            r.number,
            _fmt(r.value),
            *(_fmt(r.params.get(p.key)) for p in problem.params),
            f"{a.get('converged')}/{a.get('runs')}",
            _fmt((a.get("convergence_time") or {}).get("mean")),
            _fmt((a.get("formation_error") or {}).get("mean")),
        ]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return lines


def summary_lines(problem: TuneProblem, records, best, study_name: str, spec: str) -> list[str]:
    states = [r.state for r in records]
    n_feas = sum(r.feasible for r in records)
    n_conv = sum(r.converged_all for r in records if r.state == "COMPLETE")
    lines = [
        f"# Tuning study `{study_name}`: {problem.source}",
        "",
        f"- storage `{spec}`",
        f"- objective `{problem.objective_label}`, statistic `{problem.statistic.text()}`"
        f" over {problem.runs_per_trial} run(s) per trial"
        + (
            f" (init `{problem.init.text()}`, seed {problem.seed})"
            if problem.samples
            else " (the scenario's own initial state)"
        ),
        f"- constraints: {', '.join(problem.constraint_names)} (feasible when <= 0)",
    ]
    for p in problem.params:
        lines.append(f"- `{p.key}` in `{p.text()}`")
    lines += [
        f"- {len(records)} trials: {states.count('COMPLETE')} complete, "
        f"{states.count('FAIL')} failed, {states.count('RUNNING')} running; "
        f"{n_feas} feasible; {n_conv} converged in every run",
        "",
    ]
    if best is None:
        lines.append("No trial is feasible, so no `best.toml` was written.")
    else:
        a = best.attrs
        lines.append(
            f"Best: trial {best.number}, value {best.value:.6g}, converged in "
            f"{a.get('converged')}/{a.get('runs')} runs; "
            + ", ".join(f"`{k}` = {v!r}" for k, v in best.params.items())
            + ". Written to `best.toml`."
        )
        for msg in at_bounds(problem, best):
            lines += ["", f"Note: {msg}."]
        if not best.converged_all:
            lines.append("")
            lines.append(
                "**No feasible trial converged in every run**: the best is the "
                "least bad, not a working set of gains."
            )
    lines += ["", *top_table(problem, records, 10)]
    errors = [r for r in records if r.error]
    if errors:
        lines += ["", f"{len(errors)} trials failed on invalid input; first: {errors[0].error}"]
    return lines

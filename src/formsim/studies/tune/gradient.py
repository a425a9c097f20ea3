"""Gradient-based tuning: Adam restarts on a smooth surrogate of the objective (issue 18).

``tune(..., method="gradient")`` splits the ``trials`` between ``restarts`` descents.
Each starts at a seeded uniform draw in the *unit coordinates* of the search space,
``z = (log p - log lo) / (log hi - log lo)`` for a ``log:LO:HI`` space and
``z = (p - lo) / (hi - lo)`` for ``LO:HI`` (the draw is TPE's log-uniform or uniform
start-up draw), and takes optax Adam steps of learning rate ``lr`` in ``z``, clipped to
``[0, 1]`` (the bounds).

The descent minimises a surrogate, the same statistic over the initial states (mean,
max, median or quantile, as :class:`~.objective.Statistic`) of the per-run weighted sum
of smooth stand-ins for the objectives (:data:`SURROGATES`), each with its gradient from
:func:`formsim.value_and_grad` (one run per metric and initial state: reverse mode
through the whole run, by the JAX engine). Every iterate is also scored by
:func:`~.objective.evaluate` (the numba runs, the real objective and constraints) and
stored in the study as a completed trial with the user attributes and constraints of a
TPE trial (:func:`~.trials.trial_fields`), plus ``method`` (``"gradient"``), ``restart``,
``step``, ``surrogate`` (its value, or None), ``surrogate_runs`` and, where the gradient
was refused, ``surrogate_error``; so every output of the study is written as for TPE.

The descent does not see the constraints: they decide feasibility, and so the best
trial, as for every trial. Where :func:`formsim.value_and_grad` refuses an iterate (a
run that collides) or returns a value that is not finite, the next iterate lies halfway
back to the last iterate that had a gradient (the Adam state is kept); a refused start
is replaced by a fresh draw. Either way the refused iterate is a trial, scored by its
evaluation (infeasible if it collided), and counts against the budget.
"""

from __future__ import annotations

import datetime
import math
import signal
from collections.abc import Mapping, Sequence

import numpy as np

from ...checks import integer
from ...errors import FormsimError
from .objective import Evaluation, Statistic, _initial_states, evaluate
from .problem import TuneProblem
from .space import ParamSpec

__all__ = [
    "SURROGATES",
    "DEFAULT_RESTARTS",
    "DEFAULT_LR",
    "check_gradient",
    "differentiable_keys",
    "run_gradient",
]

#: The smooth metric of :data:`formsim.backends.jax_engine.METRICS` that stands in for
#: each objective: ``time_weighted_error`` (``(2/T²) ∫ t e(t) dt``, docs/jax.md) for the
#: convergence time, which is a step function of the gains.
SURROGATES = {
    "convergence_time": "time_weighted_error",
    "formation_error": "formation_error",
    "control_effort": "control_effort",
}
DEFAULT_RESTARTS = 4
#: Adam's step in unit coordinates: about 5 % of each range per step at first.
DEFAULT_LR = 0.05
_LABEL = "--method gradient"


def _require() -> None:
    """jax (float64) and optax, or a one-line error naming the extra."""
    try:
        import jax
        import optax  # noqa: F401
    except ImportError:
        raise FormsimError(
            _LABEL, "needs the optional extra (jax, optax): pip install 'formsim[jax]'"
        ) from None
    jax.config.update("jax_enable_x64", True)


def check_gradient(
    problem: TuneProblem,
    *,
    trials: int,
    restarts: int | None,
    lr: float | None,
    workers: int,
    sampler: str | None,
) -> tuple[int, float]:
    """Refuse, in one line naming the option and its fix, what the gradient method
    cannot run; return ``(restarts, lr)`` with their defaults filled in.

    Raises
    ------
    FormsimError
        Without jax or optax; for ``workers > 1``, a ``sampler``, a search space that is
        not a float range, a scenario the JAX engine does not run, a key it does not
        differentiate (:func:`differentiable_keys`), ``trials`` below ``restarts`` or a
        bad ``restarts`` or ``lr``.
    """
    _require()
    if sampler is not None:
        raise FormsimError("--sampler", "picks an Optuna sampler; drop it with --method gradient")
    if workers != 1:
        raise FormsimError(
            "--workers", f"({workers}): --method gradient runs in one process; drop --workers"
        )
    for p in problem.params:
        if p.kind != "float":
            raise FormsimError(
                f"--param {p.key}={p.spec}",
                "--method gradient searches float ranges (log:LO:HI or LO:HI) only; "
                "search this key with --method optuna, or fix it with --set",
            )
    keys = differentiable_keys(problem.scenario)
    for p in problem.params:
        if p.key not in keys:
            raise FormsimError(
                f"--param {p.key}={p.spec}",
                f"--method gradient differentiates {', '.join(keys)} here; "
                "search this key with --method optuna, or fix it with --set",
            )
    restarts = integer("--restarts", DEFAULT_RESTARTS if restarts is None else restarts, minimum=1)
    if trials and trials < restarts:
        raise FormsimError(
            "--trials",
            f"({trials}) is fewer than --restarts ({restarts}); each restart needs a "
            "step: give more --trials or fewer --restarts",
        )
    lr = DEFAULT_LR if lr is None else lr
    if isinstance(lr, bool) or not isinstance(lr, int | float) or not math.isfinite(lr) or lr <= 0:
        raise FormsimError("--lr", f"({lr!r}) must be a finite number > 0")
    return restarts, float(lr)


def differentiable_keys(scenario) -> tuple[str, ...]:
    """The scalar scenario keys :func:`formsim.value_and_grad` differentiates for
    ``scenario`` (a ``--param`` is a scalar: ``protocol.a``, ``protocol.beta``,
    ``protocol.gamma`` and ``reference.gain`` for the paper protocol).

    Raises
    ------
    FormsimError
        Naming ``--method gradient``, where the JAX engine does not run the scenario.
    """
    from ...backends import jax_engine

    try:
        run = jax_engine.prepare(scenario)
    except FormsimError as exc:
        raise FormsimError(_LABEL, f"the JAX engine cannot run this scenario: {exc}") from None
    keys = getattr(run, "keys", jax_engine.KEYS)
    return tuple(k for k in keys if k in run.params and np.ndim(run.params[k]) == 0)


def _decode(params: Sequence[ParamSpec], z: np.ndarray) -> dict[str, float]:
    """``{key: value}`` at unit coordinates ``z``, inside the bounds."""
    out = {}
    for p, zi in zip(params, z, strict=True):
        if p.log:
            lo, hi = math.log(p.low), math.log(p.high)
            v = math.exp(lo + float(zi) * (hi - lo))
        else:
            v = p.low + float(zi) * (p.high - p.low)
        out[p.key] = min(max(v, float(p.low)), float(p.high))
    return out


def _dvalue_dz(params: Sequence[ParamSpec], values: Mapping[str, float]) -> np.ndarray:
    return np.array(
        [
            values[p.key] * (math.log(p.high) - math.log(p.low)) if p.log else p.high - p.low
            for p in params
        ]
    )


def _combine(stat: Statistic, values: np.ndarray, grads: np.ndarray) -> tuple[float, np.ndarray]:
    """The statistic of the per-run surrogates ``values`` ``(M,)`` and its gradient from
    theirs ``grads`` ``(M, P)``: numpy's linear quantile is a weighted pair of order
    statistics, so its gradient is theirs, weighted alike."""
    if stat.kind == "mean":
        return float(values.mean()), grads.mean(axis=0)
    q = {"max": 1.0, "median": 0.5}.get(stat.kind, stat.q)
    order = np.argsort(values, kind="stable")
    pos = q * (values.size - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, values.size - 1)
    f = pos - lo
    i, j = order[lo], order[hi]
    return float((1 - f) * values[i] + f * values[j]), (1 - f) * grads[i] + f * grads[j]


def _surrogate(
    problem: TuneProblem, values: Mapping[str, float]
) -> tuple[float | None, np.ndarray | None, int, str | None]:
    """The surrogate at ``values``: ``(value, gradient, runs, None)``, or ``(None, None,
    runs, why)`` where it is refused.

    ``value`` is the problem's statistic over its initial states of each run's weighted
    sum of :data:`SURROGATES`; ``gradient`` ``(P,)`` its derivative with respect to each
    searched key, in the order of ``problem.params``; ``runs`` the
    :func:`formsim.value_and_grad` runs made (metrics × initial states, up to the
    refusal). It is refused where :func:`formsim.value_and_grad` refuses a run (one that
    collides, or that the engine does not run), or where a value or derivative is not
    finite (a run that blew up).
    """
    from ...backends.jax_engine import value_and_grad

    keys = [p.key for p in problem.params]
    sc = problem.scenario_for(values)
    x0, v0 = _initial_states(problem, sc)
    per_value = np.zeros(len(x0))
    per_grad = np.zeros((len(x0), len(keys)))
    runs = 0
    for s in range(len(x0)):
        run = sc if problem.samples is None else sc.with_state(x0[s], v0[s])
        for name, w in problem.weights.items():
            if w <= 0:
                continue
            metric = SURROGATES[name]
            runs += 1
            try:
                val, g = value_and_grad(run, metric, keys)
            except FormsimError as exc:
                return None, None, runs, str(exc)
            grad = np.array([g[k] for k in keys], dtype=float)
            if not (math.isfinite(val) and np.isfinite(grad).all()):
                return (
                    None,
                    None,
                    runs,
                    (
                        f"{metric} of run {s} is {val!r} with derivatives {grad.tolist()} "
                        "(not finite): the run blew up"
                    ),
                )
            per_value[s] += w * val
            per_grad[s] += w * grad
    value, grad = _combine(problem.statistic, per_value, per_grad)
    return value, grad, runs, None


def _record(study, problem: TuneProblem, values: dict, ev, started, extra: dict) -> None:
    """Store one iterate in ``study`` as a trial: completed with its evaluation, or failed
    (``ev`` the FormsimError that :func:`evaluate` raised) as a TPE trial would be."""
    from optuna.trial import TrialState, create_trial

    from .trials import trial_fields

    dists = {p.key: p.distribution() for p in problem.params}
    if isinstance(ev, Evaluation):
        attrs, cons = trial_fields(problem, ev)
        trial = create_trial(
            value=ev.value,
            params=values,
            distributions=dists,
            user_attrs={**attrs, **extra},
            constraints=cons,
        )
    else:
        trial = create_trial(
            state=TrialState.FAIL,
            params=values,
            distributions=dists,
            user_attrs={"error": str(ev), **extra},
        )
    trial.datetime_start = started
    trial.datetime_complete = datetime.datetime.now()
    study.add_trial(trial)


def run_gradient(
    problem: TuneProblem,
    spec: str,
    name: str,
    n_before: int,
    trials: int,
    restarts: int,
    lr: float,
    progress: bool = False,
) -> tuple[bool, int]:
    """Run ``trials`` iterates in ``restarts`` Adam descents, each stored as a trial of the
    study ``name`` in ``spec``; returns ``(interrupted, surrogate runs)``.

    Restart ``r`` takes ``trials // restarts`` steps, one more for ``r < trials %
    restarts``. The starts are drawn from ``SeedSequence((seed, n_before))``, so a fresh
    study is reproducible and a resumed one does not replay its first starts. A Ctrl-C
    stops after the running iterate; a second one at once.
    """
    import optax
    import optuna

    from .storage import open_storage
    from .trials import progress_bar, stop_on

    _require()
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    study = optuna.load_study(study_name=name, storage=open_storage(spec))
    params = problem.params
    rng = np.random.default_rng(np.random.SeedSequence((problem.seed, n_before)))
    steps = [trials // restarts + (r < trials % restarts) for r in range(restarts)]
    opt = optax.adam(lr)
    runs_total = 0
    bar = progress_bar(trials, progress)
    try:
        with stop_on(signal.SIGINT) as got:
            for r, n_steps in enumerate(steps):
                z = rng.random(len(params))
                state = opt.init(z)
                last = None  # the last iterate whose gradient was given
                for k in range(n_steps):
                    if got:
                        return True, runs_total
                    values = _decode(params, z)
                    started = datetime.datetime.now()
                    try:
                        ev = evaluate(problem, values)
                    except FormsimError as exc:
                        ev = exc
                    s, g, runs, why = _surrogate(problem, values)
                    runs_total += runs
                    extra = {"method": "gradient", "restart": r, "step": k, "surrogate": s}
                    extra["surrogate_runs"] = runs
                    if why is not None:
                        extra["surrogate_error"] = why
                    _record(study, problem, values, ev, started, extra)
                    bar.update(1)
                    if s is None:
                        if last is None:
                            z = rng.random(len(params))
                            state = opt.init(z)
                        else:
                            z = 0.5 * (last + z)
                        continue
                    last = z
                    gz = g * _dvalue_dz(params, values)
                    updates, state = opt.update(gz, state, z)
                    z = np.clip(np.asarray(optax.apply_updates(z, updates), dtype=float), 0, 1)
            return bool(got), runs_total
    finally:
        bar.close()

"""``formsim compare``: run several protocols on one scenario and measure them the same way.

Each protocol runs on the same agents, graph, formation, obstacles, reference,
actuator limits, integrator and tolerances; only ``[protocol]`` differs. What makes the
comparison fair, and what the outputs record so that a reader can check it:

- **Parameters.** :func:`protocol_parameters` resolves every parameter a protocol runs
  with, defaults and derived values included (Olfati-Saber's lattice spacing ``d`` and
  damping ``c2 = 2 sqrt(c1)``, the CBF's ``d_min``); ``compare.csv`` and ``compare.md``
  list them, and ``compare-<protocol>.toml`` is the full scenario each protocol ran
  (``formsim run compare-paper.toml`` reruns its row).
- **Starts** (``samples``). Every protocol runs from the same ``M`` random initial
  states (common random numbers): sample ``s`` is
  ``initial_state(scenario, init, seed, 0, s)``, the draw of ``formsim sweep --samples M
  --seed S``'s only grid point. The summary then gives each protocol's outcome counts,
  success rate (outcome ``formed``) with its Wilson interval, Kaplan-Meier median
  convergence time (runs that never converge are censored at ``t_final``), and medians
  of final formation error, control effort and peak ``||u||`` with exact intervals; and
  pairs every protocol with the first, start by start (McNemar's test of success, the
  median paired difference of each metric).
- **Budget** (``tune_each``). Every protocol gets the same Optuna study: the same number
  of trials, objective, statistic and starts (:func:`formsim.studies.tune.tune`), over a
  default search space of its own gains (:func:`default_space`) or the ``--tune-param``
  ranges; the compared runs then use each study's best trial.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormsimError
from ..metrics import METRICS, formation_error_series
from ..outcome import OUTCOMES
from ..protocols.build import PROTOCOL_NAMES, PROTOCOL_OPTIONS
from ..protocols.filters import default_d_min
from ..protocols.user import is_user_name, resolve_law
from ..scenario import Scenario, scenario_from_dict
from ..simulate import simulate
from . import stats

__all__ = [
    "COLUMNS",
    "METRIC_COLUMNS",
    "SAMPLE_METRICS",
    "Comparison",
    "Tuning",
    "compare",
    "compare_study",
    "default_space",
    "parse_protocols",
    "parse_tune_params",
    "protocol_parameters",
    "protocol_scenario",
    "scenario_key",
    "table_lines",
    "write_comparison",
]

#: The metrics compared, in column order; headers and units come from :data:`METRICS`.
METRIC_COLUMNS = (
    "convergence_time",
    "formation_error",
    "velocity_disagreement",
    "min_obstacle_clearance",
    "min_agent_distance",
    "control_effort",
    "max_control",
)

#: (column, header, unit) of the comparison table of single runs
COLUMNS = (
    ("protocol", "protocol", ""),
    ("status", "status", ""),
    ("outcome", "outcome", ""),
    *((k, METRICS[k].label, METRICS[k].unit) for k in METRIC_COLUMNS),
    ("wall_time", "wall time", "s"),
)

#: The metrics summarised by their median (and paired differences) with ``samples``.
SAMPLE_METRICS = ("formation_error", "control_effort", "max_control")

#: The gains searched by default with ``tune_each``, per protocol family (see
#: :func:`default_space`). The CBF's ``margin`` is a clearance the user asks for, not a
#: gain, so it is not searched: tuning it down would buy speed with safety.
TUNED_BY_DEFAULT = {
    "paper": ("paper.a", "paper.beta", "paper.gamma"),
    # its obstacle term is the paper's, so its gain is searched too, as for the paper
    "linear-consensus": ("linear-consensus.k_p", "linear-consensus.k_v", "paper.gamma"),
    "olfati-saber": ("olfati-saber.c1_alpha", "olfati-saber.c1_beta", "olfati-saber.c1_gamma"),
    "cbf": ("cbf.k0", "cbf.k1"),
}
#: A default range spans this factor either side of the value the protocol runs with.
SPAN = 10.0


def parse_protocols(spec: str) -> list[str]:
    """``"paper,olfati-saber+cbf"`` -> names, checked against the known protocols (a user
    law's ``"module:Class"`` must import)."""
    names = [s.strip() for s in spec.split(",") if s.strip()]
    valid = set(PROTOCOL_NAMES) | {f"{n}+cbf" for n in PROTOCOL_NAMES}
    if not names:
        raise FormsimError("--protocols", "give at least one protocol, e.g. paper,paper+cbf")
    for name in names:
        if is_user_name(name):  # a user law, "module:Class" (docs/user-laws.md)
            resolve_law(name.removesuffix("+cbf"), "--protocols")
        elif name not in valid:
            raise FormsimError(
                "--protocols", f"unknown protocol {name!r}; choose from {', '.join(sorted(valid))}"
            )
    if len(set(names)) != len(names):
        raise FormsimError("--protocols", "lists a protocol twice")
    return names


# -- each protocol's scenario and parameters ---------------------------------------------


def scenario_key(parameter: str) -> str:
    """The scenario's dotted key of a parameter: ``paper.a`` -> ``protocol.a``,
    ``cbf.k0`` -> ``protocol.cbf.k0``."""
    family, _, name = parameter.partition(".")
    return f"protocol.{name}" if family == "paper" else f"protocol.{family}.{name}"


def protocol_scenario(
    scenario: Scenario,
    name: str,
    params: Mapping | None = None,
    values: Mapping | None = None,
) -> Scenario:
    """``scenario`` run by protocol ``name``.

    ``params`` maps a family (``"paper"``, ``"linear-consensus"``, ``"olfati-saber"``,
    ``"cbf"``) to parameter overrides, as ``--param`` gives them; ``values`` are dotted
    scenario keys set last (a tuning study's best trial).
    """
    from ..scenario import set_dotted

    base = scenario.to_dict()
    data = {**base, "protocol": {**base["protocol"], "name": name}}
    if name.removesuffix("+cbf") != scenario.protocol.base:  # another law's parameters
        data["protocol"].pop("user", None)
    for key, table in (params or {}).items():
        if key == "paper":
            data["protocol"].update(table)
        else:
            data["protocol"][key] = {**data["protocol"].get(key, {}), **table}
    for key, value in (values or {}).items():
        set_dotted(data, key, value)
    return scenario_from_dict(data)


def protocol_parameters(scenario: Scenario) -> dict[str, Any]:
    """Every parameter the scenario's protocol runs with, resolved, as ``{name: value}``.

    Names are ``FAMILY.KEY`` as ``--param`` takes them (``paper.a``,
    ``olfati-saber.d``, ``cbf.k0``). Defaults are included and derived values resolved
    as :func:`formsim.protocols.build.build_protocol` resolves them: Olfati-Saber's
    ``d`` (the formation's nearest-neighbour distance) and ``c2_* = 2 sqrt(c1_*)``
    (Olfati-Saber 2006), the CBF's ``d_min`` (``collision_distance + margin``). Linear
    consensus lists the paper's ``gamma``: it runs with the paper's obstacle term.
    """
    p = scenario.protocol
    out: dict[str, Any] = {}
    if p.base == "paper":
        out.update({"paper.a": p.a, "paper.beta": p.beta, "paper.gamma": p.gamma})
        out["paper.kernel"] = p.kernel if isinstance(p.kernel, str) else repr(p.kernel)
    elif p.base == "linear-consensus":
        for key in PROTOCOL_OPTIONS["linear-consensus"]:
            out[f"linear-consensus.{key}"] = p.option("linear-consensus", key)
        out["paper.gamma"] = p.gamma
    elif is_user_name(p.base):  # a user law: its parameters, defaults included
        from ..protocols.user import user_values

        law = resolve_law(p.base)
        out.update({f"user.{k}": v for k, v in user_values(law, p.options.get("user", {})).items()})
        if law.mode == "add":  # the paper's terms it runs with
            out.update({"paper.a": p.a, "paper.beta": p.beta, "paper.gamma": p.gamma})
        elif law.obstacle:
            out["paper.gamma"] = p.gamma
    else:
        opts = {k: p.option("olfati-saber", k) for k in PROTOCOL_OPTIONS["olfati-saber"]}
        if opts["d"] is None:  # as formsim.protocols.build.olfati_saber_term
            h = scenario.formation.distances
            opts["d"] = float(h[h > 0].min()) if scenario.n > 1 else 1.0
        for g in ("alpha", "beta", "gamma"):  # as OlfatiSaberTerm.__init__
            if opts[f"c2_{g}"] is None:
                opts[f"c2_{g}"] = 2.0 * math.sqrt(opts[f"c1_{g}"])
        out.update({f"olfati-saber.{k}": v for k, v in opts.items()})
    if p.cbf:
        margin, d_min = p.option("cbf", "margin"), p.option("cbf", "d_min")
        if d_min is None:
            d_min = default_d_min(scenario.collision_distance, margin)
        out.update(
            {
                "cbf.margin": margin,
                "cbf.d_min": d_min,
                "cbf.k0": p.option("cbf", "k0"),
                "cbf.k1": p.option("cbf", "k1"),
            }
        )
    return {k: (float(v) if isinstance(v, int | float) else v) for k, v in out.items()}


def default_space(scenario: Scenario) -> list:
    """The default search space of the scenario's protocol, one ParamSpec per gain.

    The gains of :data:`TUNED_BY_DEFAULT` for the protocol's family (and the CBF's, with
    ``+cbf``), each log-uniform over ``[v / 10, 10 v]`` around the value ``v`` the
    protocol runs with (:func:`protocol_parameters`); for a user law, its positive
    parameters. Olfati-Saber's ``c2_*`` follow their ``c1_*`` (``2 sqrt(c1)``) unless given.
    """
    from .tune import parse_param

    p = scenario.protocol
    values = protocol_parameters(scenario)
    if is_user_name(p.base):  # a user law: its own positive parameters
        names = [k for k, v in values.items() if k.startswith("user.") and v > 0]
    else:
        names = list(TUNED_BY_DEFAULT[p.base])
    names += list(TUNED_BY_DEFAULT["cbf"]) if p.cbf else []
    return [
        parse_param(f"{scenario_key(n)}=log:{values[n] / SPAN!r}:{values[n] * SPAN!r}")
        for n in names
    ]


def parse_tune_params(items: Sequence[str], scenarios: Mapping[str, Scenario]) -> dict:
    """``--tune-param FAMILY.KEY=SPEC`` ranges -> ``{protocol: [ParamSpec, ...]}``.

    Each range replaces (or adds to) the default space of every compared protocol that
    runs with that parameter (:func:`protocol_parameters`): ``paper.a`` reaches ``paper``
    and ``paper+cbf``, ``cbf.k0`` every ``+cbf``. SPEC is tune's ``--param`` syntax.
    """
    from .tune import parse_param

    spaces = {name: {s.key: s for s in default_space(sc)} for name, sc in scenarios.items()}
    used = {name: set(protocol_parameters(sc)) for name, sc in scenarios.items()}
    every = sorted(set().union(*used.values()))
    for item in items:
        label = f"--tune-param {item}"
        name, sep, spec = str(item).partition("=")
        name = name.strip()
        if not sep or "." not in name:
            raise FormsimError(
                label, "must look like PROTOCOL.KEY=SPEC, e.g. paper.a=log:1:50 or cbf.k0=log:1:20"
            )
        targets = [p for p in scenarios if name in used[p]]
        if not targets:
            raise FormsimError(
                label,
                f"no compared protocol runs with {name!r}; choose from {', '.join(every)}",
            )
        spec_ = parse_param(f"{scenario_key(name)}={spec}", label)
        for p in targets:
            spaces[p][spec_.key] = spec_
    return {name: list(space.values()) for name, space in spaces.items()}


# -- running ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tuning:
    """One protocol's tuning study, as the comparison used it.

    Attributes
    ----------
    space : list of ParamSpec
        The searched keys and ranges.
    trials : int
        Trials in the study; ``complete`` and ``feasible`` of them finished and met the
        constraints (no collision, no divergence).
    best_value : float or None
        The best feasible trial's value (None: no feasible trial; the protocol then ran
        with its starting gains).
    values : dict
        The best trial's ``{scenario key: value}`` (empty without a feasible trial).
    folder : Path
        Where the study was written (``study.db``, ``trials.csv``, ``best.toml``).
    wall_s : float
    """

    space: list
    trials: int
    complete: int
    feasible: int
    best_value: float | None
    values: dict
    folder: Path
    wall_s: float
    objective: str
    samples: int | None
    seed: int


@dataclass
class Comparison:
    """What :func:`compare_study` ran.

    Attributes
    ----------
    scenario : Scenario
        The scenario as given (with ``--set``).
    scenarios : dict
        ``{protocol: Scenario}`` each protocol ran (tuned gains applied).
    parameters : dict
        ``{protocol: {parameter: value}}``, from :func:`protocol_parameters`.
    results : dict or None
        ``{protocol: Result}``: one run from the scenario's own state (no ``samples``).
    batches : dict or None
        ``{protocol: BatchResult}`` from the common starts ``x0``, ``v0``.
    x0, v0 : ndarray, shape (M, n, d), or None
        The starts every protocol ran from (``samples``).
    tuning : dict or None
        ``{protocol: Tuning}`` (``tune_each``).
    """

    scenario: Scenario
    scenarios: dict
    parameters: dict
    results: dict | None = None
    batches: dict | None = None
    x0: np.ndarray | None = None
    v0: np.ndarray | None = None
    samples: int | None = None
    seed: int | None = None
    init: Any = None
    tuning: dict | None = None
    params: dict = field(default_factory=dict)

    @property
    def protocols(self) -> list[str]:
        return list(self.scenarios)


def compare(
    scenario: Scenario, protocols: list[str], params: dict | None = None, progress=None
) -> dict:
    """Run ``scenario`` under each protocol; return ``{name: Result}``.

    ``params`` maps a protocol family (``"olfati-saber"``, ``"linear-consensus"``,
    ``"cbf"`` or ``"paper"``) to parameter overrides for it, e.g.
    ``{"olfati-saber": {"d": 3.0}}``; ``"user"`` to those of the user laws
    (``[protocol.user]``, given to each user law). ``progress(name)``, if given, returns a
    context manager yielding a callback of the simulated time.
    """
    results = {}
    for name in protocols:
        sc = protocol_scenario(scenario, name, params)
        with progress(name) if progress else nullcontext() as update:
            results[name] = simulate(sc, progress=update)
    return results


def compare_study(
    scenario: Scenario,
    protocols: list[str],
    params: dict | None = None,
    *,
    samples: int | None = None,
    seed: int | None = None,
    init=None,
    tune_each: int | None = None,
    tune_params: Sequence[str] = (),
    objective="convergence_time",
    tune_samples: int | None = None,
    out=None,
    plots: bool = True,
    progress=None,
    log: Callable[[str], None] | None = None,
) -> Comparison:
    """Compare ``protocols`` on ``scenario``: tuned alike (``tune_each``), on common starts
    (``samples``); see the module docstring.

    Parameters
    ----------
    scenario : Scenario
    protocols : list of str
    params : dict, optional
        ``{family: {key: value}}`` as ``--param`` (the starting gains when tuned).
    samples : int, optional
        Random initial states, the same for every protocol. Default: one run from the
        scenario's own state.
    seed : int, optional
        Seeds the starts (default 0), and the tuning studies' starts and samplers.
    init : str, optional
        The initial-state distribution (``formsim sweep --init``; default
        ``perturb:0.5:0.1``); needs ``samples`` or ``tune_samples``.
    tune_each : int, optional
        Optuna trials per protocol. Default: no tuning.
    tune_params : sequence of str
        ``FAMILY.KEY=SPEC`` ranges (:func:`parse_tune_params`).
    objective : str
        The tuning objective (:func:`formsim.studies.tune.parse_objective`).
    tune_samples : int, optional
        Starts per trial (default: the scenario's own state).
    out : path, optional
        Where the tuning studies are written (``tune-<protocol>/``); needed with
        ``tune_each``.
    plots : bool
        Tuning figures.
    progress : callable, optional
        ``progress(name)`` -> a context manager yielding a callback of simulated time
        (single runs only).
    log : callable, optional
        Called with a line of text as each protocol starts and ends.

    Raises
    ------
    FormsimError
        A bad option, naming it.
    """
    from ..checks import integer
    from .initial_states import initial_state, parse_init

    say = log or (lambda text: None)
    if samples is not None:
        samples = integer("--samples", samples, minimum=1)
    if tune_samples is not None:
        tune_samples = integer("--tune-samples", tune_samples, minimum=1)
    if seed is not None:
        seed = integer("--seed", seed, minimum=0)
        if samples is None and tune_samples is None and tune_each is None:
            raise FormsimError(
                "--seed",
                "seeds random initial states (and the tuning), so it needs --samples M "
                "or --tune-each N",
            )
    if init is not None:
        if samples is None and tune_samples is None:
            raise FormsimError(
                "--init", "draws random initial states, so it needs --samples M or --tune-samples K"
            )
        init = parse_init(init)
    if tune_each is None:
        for flag, given in (
            ("--tune-param", bool(tune_params)),
            ("--tune-samples", tune_samples is not None),
        ):
            if given:
                raise FormsimError(flag, "sets up the tuning, so it needs --tune-each N")
    else:
        tune_each = integer("--tune-each", tune_each, minimum=1)
        if out is None:
            raise FormsimError("out", "tuning writes its studies to a folder; give out")
    seed = 0 if seed is None else seed
    scenarios = {name: protocol_scenario(scenario, name, params) for name in protocols}
    tuning = None
    if tune_each is not None:
        from .tune import make_problem, parse_objective

        parse_objective(objective)
        spaces = parse_tune_params(tune_params, scenarios)
        # Every problem is checked before any study runs, so that a bad range fails fast.
        for name, sc in scenarios.items():
            make_problem(
                sc,
                spaces[name],
                objective=objective,
                samples=tune_samples,
                seed=seed,
                init=init if tune_samples is not None else None,
            )
        tuning = {}
        for name, sc in scenarios.items():
            say(f"tuning {name}: {tune_each} trials over {', '.join(s.key for s in spaces[name])}")
            tuning[name] = _tune_one(
                sc, spaces[name], tune_each, objective, tune_samples, seed, init, out, name, plots
            )
            if tuning[name].values:
                scenarios[name] = protocol_scenario(sc, name, values=tuning[name].values)
            say(f"tuned {name}: best {tuning[name].best_value!r}")
    parameters = {name: protocol_parameters(sc) for name, sc in scenarios.items()}
    comp = Comparison(
        scenario,
        scenarios,
        parameters,
        samples=samples,
        seed=seed if samples is not None else None,
        init=(init or parse_init(None)) if samples is not None else None,
        tuning=tuning,
        params=dict(params or {}),
    )
    if samples is None:
        comp.results = {}
        for name, sc in scenarios.items():
            with progress(name) if progress else nullcontext() as update:
                comp.results[name] = simulate(sc, progress=update)
        return comp
    from ..simulate import simulate_batch

    # Drawn once, from the scenario as given: every protocol starts from these arrays.
    states = [initial_state(scenario, comp.init, seed, 0, s) for s in range(samples)]
    comp.x0 = np.stack([s[0] for s in states])
    comp.v0 = np.stack([s[1] for s in states])
    comp.batches = {}
    for name, sc in scenarios.items():
        say(f"running {name} from {samples} starts")
        comp.batches[name] = simulate_batch(sc, comp.x0, comp.v0)
    return comp


def _tune_one(sc, space, trials, objective, samples, seed, init, out, name, plots) -> Tuning:
    from .tune import tune

    folder = Path(out) / f"tune-{name}"
    res = tune(
        sc,
        space,
        objective=objective,
        trials=trials,
        samples=samples,
        seed=seed,
        init=init if samples is not None else None,
        out=folder,
        plots=plots,
        study=name,
    )
    best = res.best
    return Tuning(
        space=list(space),
        trials=len(res.records),
        complete=sum(r.state == "COMPLETE" for r in res.records),
        feasible=sum(r.feasible for r in res.records),
        best_value=None if best is None else float(best.value),
        values={} if best is None else dict(best.params),
        folder=folder,
        wall_s=res.wall_s,
        objective=res.problem.objective_label,
        samples=samples,
        seed=seed,
    )


# -- summaries ----------------------------------------------------------------------------


def _row(name: str, r) -> dict:
    m = r.metrics
    clear = m["min_obstacle_clearance"]
    row = {"protocol": name, "status": r.status, "outcome": r.outcome}
    row.update({k: m[k] for k in METRIC_COLUMNS})
    row["min_obstacle_clearance"] = min(clear) if clear else None
    row["wall_time"] = r.stats["wall_time"]
    return row


def _converged(batch) -> np.ndarray:
    """Each run's convergence time, NaN where it ended on an event or never converged."""
    conv = np.asarray(batch.metrics["convergence_time"], dtype=float)
    return np.where(np.asarray(batch.status).astype(str) == "ok", conv, np.nan)


def _success(batch) -> np.ndarray:
    return np.asarray(batch.outcome) == "formed"


def _km(batch, t_final: float):
    return stats.convergence_km(_converged(batch), t_final)


def summarise(batch, t_final: float) -> dict:
    """One protocol's runs from the common starts: outcome counts and intervals."""
    outcome = np.asarray(batch.outcome)
    ok = _success(batch)
    row: dict[str, Any] = {"runs": int(outcome.size)}
    row.update({o: int((outcome == o).sum()) for o in OUTCOMES})
    row["success"] = stats.wilson(int(ok.sum()), int(ok.size))
    row["convergence_time"] = _km(batch, t_final).median
    for k in SAMPLE_METRICS:
        row[k] = stats.median_ci(np.asarray(batch.metrics[k], dtype=float))
    return row


def paired(batch, first, t_final: float) -> dict:
    """``batch`` against ``first``, start by start: McNemar's test of success and the
    median paired difference (``batch - first``) of each metric. Convergence time is
    capped at ``t_final`` (a run that never converged counts as ``t_final``)."""

    def capped(b):
        c = _converged(b)
        return np.where(np.isfinite(c), c, t_final)

    out: dict[str, Any] = {"success": stats.mcnemar(_success(batch), _success(first))}
    out["convergence_time"] = stats.paired_difference(capped(batch), capped(first))
    for k in SAMPLE_METRICS:
        out[k] = stats.paired_difference(batch.metrics[k], first.metrics[k])
    return out


def _cell(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float) and not math.isfinite(v):
        return "—"
    return f"{v:.4g}"


def table_lines(rows: list[dict]) -> list[str]:
    """The Markdown table of single runs (:data:`COLUMNS`)."""
    heads = [f"{h} ({u})" if u else h for _, h, u in COLUMNS]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row[c]) for c, _, _ in COLUMNS) + " |")
    return lines


def _label(k: str) -> str:
    m = METRICS[k]
    return f"{m.label} ({m.unit})" if m.unit else m.label


#: (key, header) of the summary table with ``samples``
SUMMARY_HEADS = (
    ("protocol", "protocol"),
    ("runs", "runs"),
    *((o, o) for o in OUTCOMES),
    ("success", "success rate [95% CI]"),
    ("convergence_time", f"KM median {_label('convergence_time')} [95% CI]"),
    *((k, f"median {_label(k)} [95% CI]") for k in SAMPLE_METRICS),
)


def _summary_cells(name: str, row: dict) -> list:
    cells: list = [name, row["runs"], *(row[o] for o in OUTCOMES)]
    cells.append(row["success"].text("{:.2f}"))
    cells += [row[k].text() for k in ("convergence_time", *SAMPLE_METRICS)]
    return cells


def _paired_heads(first: str) -> list[str]:
    return [
        "protocol",
        f"success − {first} [95% CI]",
        "McNemar p",
        f"Δ {_label('convergence_time')}, capped at T [95% CI]",
        "p",
        *(x for k in SAMPLE_METRICS for x in (f"Δ {_label(k)} [95% CI]", "p")),
    ]


def _p(v) -> str:
    return "—" if v is None else f"{v:.3g}"


def _paired_cells(name: str, pr: dict) -> list:
    mc = pr["success"]
    cells: list = [name, mc.difference.text("{:+.2f}"), _p(mc.p_value)]
    for k in ("convergence_time", *SAMPLE_METRICS):
        cells += [pr[k].median.text("{:+.4g}"), _p(pr[k].p_value)]
    return cells


def _md_table(header: Sequence[str], rows: Sequence[Sequence]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines


def _parameter_rows(comp: Comparison) -> tuple[list[str], list[list]]:
    """Rows ``[parameter, value per protocol]``; tuned values marked ``(tuned)``."""
    names: list[str] = []
    for table in comp.parameters.values():
        names += [k for k in table if k not in names]
    tuned = {
        p: {k for k in protocol_parameters(comp.scenarios[p]) if scenario_key(k) in t.values}
        for p, t in (comp.tuning or {}).items()
    }
    rows = []
    for k in names:
        row: list = [k]
        for p, table in comp.parameters.items():
            if k not in table:
                row.append("—")
                continue
            v = table[k]
            text = v if isinstance(v, str) else f"{v:.6g}"
            row.append(f"{text} (tuned)" if k in tuned.get(p, ()) else text)
        rows.append(row)
    return ["parameter", *comp.parameters], rows


def _fairness(comp: Comparison) -> list[str]:
    sc = comp.scenario
    text = [
        "How the comparison was made fair: every protocol ran the same scenario (agents, "
        "graph, formation, obstacles, reference, actuator limits, integrator and "
        "tolerances); only `[protocol]` differs, and every parameter each protocol ran "
        "with is listed below, defaults and derived values included. "
        "`compare-<protocol>.toml` is the full scenario each one ran."
    ]
    if comp.samples is not None:
        text.append(
            f"Every protocol ran from the same {comp.samples} random starts (common random "
            f"numbers: `--init {comp.init.text()}`, seed {comp.seed}; sample s is the draw "
            f"of `formsim sweep compare-<protocol>.toml --samples {comp.samples} --seed "
            f"{comp.seed} --init {comp.init.text()}`), so the paired table compares them "
            "start by start."
        )
    else:
        text.append("Every protocol ran once, from the scenario's own initial state.")
    if comp.tuning:
        t = next(iter(comp.tuning.values()))
        starts = (
            "the scenario's own initial state"
            if t.samples is None
            else f"the same {t.samples} starts per trial (seed {t.seed})"
        )
        overlap = ""
        if t.samples is not None and comp.samples is not None:
            k = min(t.samples, comp.samples)
            overlap = (
                f" The tuning's starts are the first {k} of the compared starts: in-sample "
                "for every protocol alike."
            )
        text.append(
            f"Before the comparison every protocol was tuned with the same budget: "
            f"{t.trials} Optuna trials (TPE) minimising `{t.objective}` over {starts}, "
            "each over log-uniform ranges of its own gains (one decade either side of "
            "its starting value unless --tune-param said otherwise); each then ran with "
            f"its study's best feasible trial.{overlap}"
        )
    text.append(
        f"T = {sc.time.t_final:g} s; convergence uses the scenario's tolerances "
        f"({sc.formation_tolerance:g} m, {sc.velocity_tolerance:g} m/s)."
    )
    return [" ".join(text)]


def _tuning_lines(comp: Comparison) -> list[str]:
    if not comp.tuning:
        return []
    rows = []
    for name, t in comp.tuning.items():
        space = ", ".join(f"`{s.key}={s.text()}`" for s in t.space)
        best = (
            "no feasible trial: ran with its starting gains"
            if t.best_value is None
            else (f"{t.best_value:.4g}")
        )
        rows.append([name, space, t.trials, t.feasible, best, f"{t.folder.name}/", t.wall_s])
    head = ["protocol", "search space", "trials", "feasible", "best value", "study", "wall (s)"]
    return ["## Tuning", "", *_md_table(head, rows), ""]


def _csv_value(v):
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def write_comparison(
    comparison, out: Path, *, plots: bool = True, latex: bool = False, html: bool = True
) -> list[dict]:
    """Write ``compare.csv``, ``compare.md``, ``compare-<protocol>.toml`` and figures (and
    ``compare.tex`` with ``latex``, and ``compare.html`` with ``html`` where the comparison
    holds one run per protocol: every protocol on one synced timeline); return the
    table's rows.

    ``comparison`` is a :class:`Comparison`, or ``{name: Result}`` from :func:`compare`.
    """
    if not isinstance(comparison, Comparison):
        first = next(iter(comparison.values()))
        scenarios = {name: r.scenario for name, r in comparison.items()}
        comparison = Comparison(
            first.scenario,
            scenarios,
            {n: protocol_parameters(s) for n, s in scenarios.items()},
            results=dict(comparison),
        )
    comp = comparison
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, sc in comp.scenarios.items():
        (out / f"compare-{name}.toml").write_text(sc.to_toml(), encoding="utf-8")
    pnames = _parameter_rows(comp)[1]
    param_cols = [f"param.{row[0]}" for row in pnames]
    sc = comp.scenario
    act = sc.actuator
    limits = "none" if act.u_max is None else f"u_max = {act.u_max:g} m/s² ({act.saturation})"
    text = [
        f"# Protocol comparison: `{sc.name}`",
        "",
        f"{sc.n} agents in {sc.dim}-D, {len(sc.obstacles)} obstacles, actuator limits: "
        f"{limits}; integrator `{sc.time.method}` (rtol {sc.time.rtol:g}), "
        f"T = {sc.time.t_final:g} s. Every protocol is measured by the same metrics "
        "(docs/outputs.md).",
        "",
        *_fairness(comp),
        "",
    ]
    tex = []
    if comp.batches is None:
        rows = [_row(name, r) for name, r in comp.results.items()]
        header = [c for c, _, _ in COLUMNS] + param_cols
        body = [[_csv_value(row[c]) for c, _, _ in COLUMNS] for row in rows]
        text += ["## Results", "", *table_lines(rows), ""]
        tex_head = [f"{h} ({u})" if u else h for _, h, u in COLUMNS]
        tex_rows = [[row[c] for c, _, _ in COLUMNS] for row in rows]
        tex.append(_tex(tex_head, tex_rows, f"{sc.name}: protocols compared"))
    else:
        t_final = sc.time.t_final
        sums = {name: summarise(b, t_final) for name, b in comp.batches.items()}
        rows = [{"protocol": name, **s} for name, s in sums.items()]
        header = ["protocol", "runs", *OUTCOMES]
        for k in ("success", "convergence_time", *SAMPLE_METRICS):
            header += [k, f"{k}_low", f"{k}_high"]
        header += param_cols
        body = []
        for name, s in sums.items():
            line = [name, s["runs"], *(s[o] for o in OUTCOMES)]
            for k in ("success", "convergence_time", *SAMPLE_METRICS):
                iv = s[k]
                line += [_csv_value(iv.estimate), _csv_value(iv.low), _csv_value(iv.high)]
            body.append(line)
        cells = [_summary_cells(name, s) for name, s in sums.items()]
        heads = [h for _, h in SUMMARY_HEADS]
        text += [
            f"## Results over {comp.samples} common starts",
            "",
            "Success: outcome `formed` (docs/outputs.md). Convergence time is censored: a "
            "run that never converged counts, held to T; its Kaplan-Meier median is — when "
            "half the runs or more never converged. Intervals are 95%: Wilson for rates, "
            "exact order-statistic intervals for medians, Brookmeyer-Crowley for the "
            "Kaplan-Meier median.",
            "",
            *_md_table(heads, cells),
            "",
        ]
        tex.append(_tex(heads, cells, f"{sc.name}: {comp.samples} common starts"))
        names = list(comp.batches)
        if len(names) > 1:
            first = comp.batches[names[0]]
            pcells = [_paired_cells(n, paired(comp.batches[n], first, t_final)) for n in names[1:]]
            text += [
                f"## Paired against `{names[0]}`",
                "",
                f"Start by start: each protocol minus `{names[0]}`. Success by McNemar's exact "
                "test with Newcombe's interval of the difference in rates; each metric by the "
                "median of the paired differences (exact interval) and the Wilcoxon "
                "signed-rank p.",
                "",
                *_md_table(_paired_heads(names[0]), pcells),
                "",
            ]
            tex.append(_tex(_paired_heads(names[0]), pcells, f"paired against {names[0]}"))
        _runs_csv(comp, out / "compare_runs.csv")
    for line, name in zip(body, comp.parameters, strict=True):
        line += [_csv_value(comp.parameters[name].get(c[6:])) for c in param_cols]
    with open(out / "compare.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(body)
    phead, prow = _parameter_rows(comp)
    text += ["## Parameters", "", *_md_table(phead, prow), ""]
    tex.append(_tex(phead, prow, "parameters of each protocol"))
    text += _tuning_lines(comp)
    text += [
        "Rerun one protocol: `formsim run compare-<protocol>.toml`"
        + (
            ""
            if comp.samples is None
            else f"; its {comp.samples} starts: `formsim sweep compare-<protocol>.toml "
            f"--samples {comp.samples} --seed {comp.seed} --init {comp.init.text()}`"
        )
        + ".",
        "",
    ]
    if comp.results is not None:
        text += ["Runs:", *(f"- `{n}`: {r.message}" for n, r in comp.results.items())]
        text += [
            f"- `{name}`: the CBF quadratic program was infeasible at "
            f"{r.metrics['cbf_infeasible_samples']} output samples and "
            f"{r.metrics['cbf_infeasible_evaluations']} right-hand-side evaluations"
            for name, r in comp.results.items()
            if "cbf_infeasible_samples" in r.metrics
            and (r.metrics["cbf_infeasible_samples"] or r.metrics["cbf_infeasible_evaluations"])
        ]
        text.append("")
    if plots and comp.results is not None:
        text += [
            "![paths](compare_paths.png)",
            "",
            "![formation error](compare_formation_error.png)",
            "",
            "![clearance](compare_clearance.png)",
            "",
        ]
        _figures(comp.results, out)
    elif plots:
        text += ["![convergence](compare_convergence.png)", ""]
        _sample_figure(comp, out)
    if html and comp.results is not None:
        from ..outputs.replay import write_compare

        write_compare(
            list(comp.results.values()),
            out / "compare.html",
            labels=list(comp.results),
            title=sc.name,
        )
        text += ["The runs replayed on one timeline: [compare.html](compare.html).", ""]
    (out / "compare.md").write_text("\n".join(text), encoding="utf-8")
    if latex:
        (out / "compare.tex").write_text("\n".join(tex), encoding="utf-8")
    return rows


def _tex(header, rows, caption: str) -> str:
    from ..outputs.latex import booktabs

    return booktabs(header, rows, caption=caption)


def _runs_csv(comp: Comparison, path: Path) -> None:
    """One row per protocol and start: its outcome and metrics (paired by ``sample``)."""
    keys = [k for k in METRIC_COLUMNS if k != "min_obstacle_clearance"]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["protocol", "sample", "status", "outcome", *keys, "min_obstacle_clearance"])
        for name, b in comp.batches.items():
            clear = np.asarray(b.metrics["min_obstacle_clearance"], dtype=float)
            for s in range(len(b)):
                c = clear[s].min() if clear.ndim == 2 and clear.shape[1] else None
                vals = [float(b.metrics[k][s]) for k in keys]
                w.writerow(
                    [name, s, b.status[s], b.outcome[s], *map(_csv_value, vals), _csv_value(c)]
                )


#: One colour per outcome in the outcome bars.
OUTCOME_COLORS = {
    "collision": "tab:red",
    "diverged": "tab:purple",
    "formed": "tab:green",
    "trapped": "tab:orange",
    "not formed": "0.6",
}


def _sample_figure(comp: Comparison, out: Path) -> None:
    """Kaplan-Meier curves of convergence time, and outcome counts, per protocol."""
    from matplotlib.figure import Figure

    t_final = comp.scenario.time.t_final
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax, bx = fig.subplots(1, 2, width_ratios=(3, 2))
    names = list(comp.batches)
    for name in names:
        km = _km(comp.batches[name], t_final)
        t = np.concatenate([[0.0], km.times, [t_final]])
        s = np.concatenate([[1.0], km.survival, [km.survival[-1] if km.n_events else 1.0]])
        ax.step(t, s, where="post", label=name)
    ax.axhline(0.5, color="0.5", ls=":", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("fraction not yet converged")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Kaplan-Meier, {comp.samples} common starts")
    ax.legend()
    ax.grid(alpha=0.3)
    bottom = np.zeros(len(names))
    for o in OUTCOMES:
        counts = np.array([(np.asarray(comp.batches[n].outcome) == o).sum() for n in names])
        if counts.any():
            bx.bar(names, counts, bottom=bottom, label=o, color=OUTCOME_COLORS[o])
            bottom += counts
    bx.set_ylabel("runs")
    bx.set_title("outcomes")
    bx.legend()
    bx.tick_params(axis="x", labelrotation=20)
    fig.suptitle(f"{comp.scenario.name}: protocols on common starts")
    fig.savefig(out / "compare_convergence.png", dpi=130)


def _figures(results: dict, out: Path) -> None:
    from matplotlib.figure import Figure

    from ..outputs.plotting import plot

    names = list(results)
    k = len(names)
    cols = min(k, 2)
    rows = int(np.ceil(k / cols))
    fig = Figure(figsize=(6.5 * cols, 4.8 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, name in zip(axes, names, strict=False):
        r = results[name]
        if r.scenario.dim == 2:
            plot(r, "paths", ax=ax, legend=False)
        else:
            ax.plot(r.x[..., 0], r.x[..., 1])
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        ax.set_title(f"{name}: {r.status}")
    for ax in axes[k:]:
        ax.set_visible(False)
    fig.suptitle(f"{results[names[0]].scenario.name}: paths by protocol")
    fig.savefig(out / "compare_paths.png", dpi=130)

    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    for name in names:
        r = results[name]
        ef = formation_error_series(r.x, r.scenario.formation.distances)
        ax.semilogy(r.t, np.maximum(ef, 1e-12), label=f"{name} ({r.status})")
    tol = results[names[0]].scenario.formation_tolerance
    ax.axhline(tol, color="0.4", ls=":", label=f"tolerance {tol:g} m")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("max |‖x_i − x_j‖ − h_ij| (m)")
    ax.set_title("formation error")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.savefig(out / "compare_formation_error.png", dpi=130)

    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    any_obstacle = False
    for name in names:
        r = results[name]
        if not r.scenario.obstacles:
            continue
        any_obstacle = True
        # moving obstacles where they are at each sample (§11.7)
        clear = np.min([ob.clearance(r.x, r.t).min(axis=1) for ob in r.scenario.obstacles], axis=0)
        ax.plot(r.t, clear, label=f"{name} ({r.status})")
        if r.event is not None and r.event.obstacle is not None:
            ax.plot([r.event.t], [0.0], "rx", ms=9)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("min over agents and obstacles of δ − r (m)")
    ax.set_title("obstacle clearance" + ("" if any_obstacle else " (no obstacles)"))
    if any_obstacle:
        ax.legend()
    ax.grid(alpha=0.3)
    fig.savefig(out / "compare_clearance.png", dpi=130)

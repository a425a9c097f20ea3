"""Gain tuning: search scenario keys with Optuna and keep the study in a database.

A *tuning problem* is a base scenario, a search space over its dotted keys
(``protocol.a=log:0.01:30``), an objective over runs, a statistic over seeded initial
states, and constraints. :func:`evaluate` scores one choice of values; :func:`tune`
drives an Optuna study (TPE by default, or with ``method="gradient"`` Adam restarts on a
smooth surrogate through the JAX engine) whose trials live in an Optuna storage
(an SQLite file in the output directory unless ``storage`` says otherwise), so that a
study can be stopped, resumed, and shared by several processes or machines. The best
trial is the feasible completed trial of least value.

Every trial of a study uses the same initial states (sample ``s`` is drawn as grid
point 0, sample ``s`` of :func:`formsim.studies.initial_states.initial_state`), so
trials differ only in their gains. See ``docs/tuning.md``.

Modules: :mod:`.space` (the search space), :mod:`.objective` (scores, statistic,
constraints, :func:`evaluate`), :mod:`.problem` (the validated problem),
:mod:`.storage` (Optuna storages and studies), :mod:`.run` (the optimisation loop and
worker processes), :mod:`.gradient` (the gradient method), :mod:`.worker` (a worker's
entry point), :mod:`.records` (trials
read back), :mod:`.outputs` (``best.toml``, ``trials.csv``, ``summary.md``, ``top.tex``) and
:mod:`.figures` (history and slice plots).
"""

from __future__ import annotations

from .objective import (
    OBJECTIVES,
    TRIAL_METRICS,
    Evaluation,
    Statistic,
    evaluate,
    failure_score,
    parse_objective,
    parse_statistic,
)
from .outputs import (
    at_bounds,
    best_description,
    cost_text,
    outcomes_text,
    success_text,
    summary_lines,
    top_rows,
    top_table,
    write_outputs,
)
from .problem import TuneProblem, make_problem
from .records import TrialRecord, best_record, trial_records
from .run import METHODS, SAMPLERS, TuneError, TuneResult, tune
from .space import PARAM_HELP, ParamSpec, parse_param
from .storage import DEFINITION_ATTR, open_storage, storage_url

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
    "failure_score",
    "open_storage",
    "storage_url",
    "TrialRecord",
    "trial_records",
    "best_record",
    "TuneResult",
    "TuneError",
    "tune",
    "write_outputs",
    "best_description",
    "at_bounds",
    "top_table",
    "top_rows",
    "success_text",
    "outcomes_text",
    "cost_text",
    "summary_lines",
    "OBJECTIVES",
    "TRIAL_METRICS",
    "SAMPLERS",
    "METHODS",
    "PARAM_HELP",
    "DEFINITION_ATTR",
]

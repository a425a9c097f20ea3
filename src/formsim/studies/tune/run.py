"""Running a study: the optimisation loop, in this process or in worker processes.

:func:`tune` opens (or continues) the study, runs its trials with :func:`_optimize`
here or in ``workers`` processes (:mod:`.worker`) that share the storage, or, with
``method="gradient"``, with the descent of :mod:`.gradient` here, and writes the
outputs (:mod:`.outputs`). A Ctrl-C lets the running trials finish first.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import formsim

from ...checks import integer
from ...errors import FormsimError
from .objective import evaluate
from .outputs import write_outputs
from .problem import TuneProblem, make_problem
from .records import TrialRecord, best_record, trial_records
from .storage import _open_study, open_storage, storage_url
from .trials import progress_bar, stop_on, trial_fields

__all__ = ["TuneError", "TuneResult", "tune", "trial_fields", "SAMPLERS", "METHODS"]

SAMPLERS = ("tpe", "random", "qmc")
#: How :func:`tune` proposes trials: Optuna's samplers, or Adam restarts on a smooth
#: surrogate (:mod:`.gradient`).
METHODS = ("optuna", "gradient")
#: The module a worker process runs (``python -m WORKER_MODULE PAYLOAD``).
WORKER_MODULE = "formsim.studies.tune.worker"


class TuneError(RuntimeError):
    """A study could not go on (a worker process failed, the storage went away).

    Every trial finished before the failure is in the storage; rerunning continues.
    """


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
    method : str
        ``"optuna"`` or ``"gradient"`` (:data:`METHODS`).
    surrogate_runs : int
        With ``method="gradient"``: the ``value_and_grad`` runs of this call (each
        surrogate metric and initial state of each trial is one).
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
    method: str = "optuna"
    surrogate_runs: int = 0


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
    max_effort: float | None = None,
    max_peak_u: float | None = None,
    sets: Mapping | None = None,
    storage: str | None = None,
    study: str | None = None,
    workers: int = 1,
    sampler: str | None = None,
    method: str = "optuna",
    restarts: int | None = None,
    lr: float | None = None,
    out="formsim-tune",
    progress: bool = False,
    plots: bool = True,
    latex: bool = False,
) -> TuneResult:
    """Search gains with Optuna and write ``best.toml``, ``trials.csv`` and figures to ``out``.

    Parameters
    ----------
    scenario, params, objective, statistic, samples, seed, init, min_clearance, sets
        The problem; see :func:`make_problem`.
    max_effort, max_peak_u : float, optional
        Cost limits (constraints ``effort`` and ``peak_u``); see :func:`make_problem`.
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
    sampler : {"tpe", "random", "qmc"}, optional
        Optuna's sampler (default ``"tpe"``); only with ``method="optuna"``.
    method : {"optuna", "gradient"}
        ``"gradient"``: ``restarts`` runs of Adam on a smooth surrogate of the objective,
        through the JAX engine (:mod:`.gradient`; needs ``formsim[jax]``); every iterate
        is scored by :func:`evaluate` and stored as a trial of the same study.
    restarts : int, optional
        With ``method="gradient"``: descents from seeded random starts (default 4);
        ``trials`` is split between them.
    lr : float, optional
        With ``method="gradient"``: Adam's learning rate in the unit coordinates of the
        search space (default 0.05: a step of about 5 % of each range).
    out : path
        Output directory.
    progress : bool
        Show a progress bar on stderr.
    plots : bool
        Write ``history.png`` and ``slice.png``.
    latex : bool
        Write ``top.tex``, the table of the best trials (booktabs).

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
        max_effort=max_effort,
        max_peak_u=max_peak_u,
        sets=sets,
    )
    trials = integer("--trials", trials, minimum=0)
    workers = integer("--workers", workers, minimum=1)
    if method not in METHODS:
        raise FormsimError(
            "--method", f"unknown method {method!r}; choose from {', '.join(METHODS)}"
        )
    if method == "gradient":
        from .gradient import check_gradient

        restarts, lr = check_gradient(
            problem, trials=trials, restarts=restarts, lr=lr, workers=workers, sampler=sampler
        )
    else:
        for label, given in (("--restarts", restarts), ("--lr", lr)):
            if given is not None:
                raise FormsimError(
                    label, "applies to --method gradient only; drop it, or add --method gradient"
                )
        sampler = "tpe" if sampler is None else sampler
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
    surrogate_runs = 0
    error: BaseException | None = None
    try:
        if trials and method == "gradient":
            from .gradient import run_gradient

            interrupted, surrogate_runs = run_gradient(
                problem, spec, name, n_before, trials, restarts, lr, progress
            )
        elif trials and workers == 1:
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
    files = write_outputs(the_study, problem, records, best, out, spec, plots=plots, latex=latex)
    result = TuneResult(
        the_study,
        problem,
        records,
        best,
        n_before,
        len(records),
        spec,
        files,
        wall,
        interrupted,
        method,
        surrogate_runs,
    )
    if error is not None:
        raise error
    if interrupted:
        raise KeyboardInterrupt(result)
    return result


def _run_here(problem, spec, name, sampler, n_before, trials, progress) -> bool:
    bar = progress_bar(trials, progress)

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

    Each worker is ``python -m formsim.studies.tune.worker PAYLOAD``, a fresh interpreter that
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
    # The folder that holds this formsim, so that a worker imports the same code even
    # when it is not installed (a checkout on sys.path).
    pkg_root = str(Path(formsim.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, env.get("PYTHONPATH")) if p)
    bar = progress_bar(trials, progress)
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
                        [sys.executable, "-m", WORKER_MODULE, str(payload)],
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


# -- one process's trials ----------------------------------------------------------------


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
        attrs, cons = trial_fields(problem, ev)
        for key, val in attrs.items():
            trial.set_user_attr(key, val)
        for cname, c in cons.items():
            trial.set_constraint(cname, c)
        return ev.value

    return objective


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
    with stop_on(stop_signal, study) as got:
        study.optimize(
            _objective(problem),
            n_trials=n_trials,
            catch=(FormsimError,),
            callbacks=list(callbacks),
            gc_after_trial=False,
        )
    return bool(got)

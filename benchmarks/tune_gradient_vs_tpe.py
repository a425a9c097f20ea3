"""Gradient-based tuning against TPE, at equal seeds: simulations to reach a value.

    python benchmarks/tune_gradient_vs_tpe.py                   # the table in docs/tuning.md
    python benchmarks/tune_gradient_vs_tpe.py --trials 20 --seeds 0 --objectives formation_error
    python benchmarks/tune_gradient_vs_tpe.py --lr 0.01          # another learning rate
    python benchmarks/tune_gradient_vs_tpe.py --time-method scenario   # the scenarios' dopri5

For each problem (octahedron-3d with ``protocol.a=log:0.1:100``,
``protocol.beta=log:0.1:100``; paper-a with ``protocol.a=log:0.01:30``,
``protocol.beta=log:0.1:100``), each objective and each seed, two fresh studies of
``--trials`` trials each: TPE (``formsim tune``'s default sampler) and the gradient
method (``method="gradient"``, its default restarts and learning rate unless ``--restarts``
or ``--lr`` say otherwise), both seeded with
the same seed and both with ``--set time.method=rk4`` (dt the scenario's; with
``--time-method scenario``, the scenario's own method, dopri5 for both), from the
scenario's own initial state, without plots.

The rule. A study's *best so far* after k trials is its least feasible value among
trials 0..k-1. The *target* of a (problem, objective, seed) is the larger of the two
studies' final best values: the value both methods reach within the budget. For each
method the table gives the number of trials, counted from 1, up to the first trial whose
feasible value is at or below the target. Each trial is one numba run (``evaluate``:
one initial state); a gradient trial is also one ``formsim.value_and_grad`` run per
surrogate metric (counted from the trials' ``surrogate_runs``), up to and including that
trial. The wall times are each whole study's (``TuneResult.wall_s``), after a warm-up
that compiles the numba kernels and the JAX runners of every shape and metric.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

PROBLEMS = {
    "octahedron-3d": ["protocol.a=log:0.1:100", "protocol.beta=log:0.1:100"],
    "paper-a": ["protocol.a=log:0.01:30", "protocol.beta=log:0.1:100"],
}
SETS: dict = {"time.method": "rk4"}


def study(name, params, objective, seed, method, trials, out, **kw):
    """One study: its per-trial values (inf where infeasible or failed), the cumulative
    value_and_grad runs per trial, and its wall time (s)."""
    from formsim.studies.tune import tune

    res = tune(
        name,
        params,
        objective=objective,
        trials=trials,
        seed=seed,
        sets=SETS,
        method=method,
        out=out,
        plots=False,
        **kw,
    )
    values = np.array(
        [r.value if r.feasible and r.value is not None else np.inf for r in res.records]
    )
    runs = np.cumsum(
        [res.study.trials[r.number].user_attrs.get("surrogate_runs", 0) for r in res.records]
    )
    return values, runs, res.wall_s


def reached(values: np.ndarray, target: float) -> int | None:
    """Trials (from 1) up to the first whose value is at or below ``target``."""
    hit = np.flatnonzero(values <= target)
    return int(hit[0]) + 1 if hit.size else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--objectives", default="formation_error,convergence_time")
    ap.add_argument("--problems", default=",".join(PROBLEMS))
    ap.add_argument("--restarts", type=int, default=None, help="Gradient restarts (default 4).")
    ap.add_argument("--lr", type=float, default=None, help="Adam's learning rate (default 0.05).")
    ap.add_argument(
        "--time-method",
        choices=["rk4", "scenario"],
        default="rk4",
        help="rk4 (--set time.method=rk4), or the scenario's own method.",
    )
    ap.add_argument("--json", default=None, help="Also write the rows here.")
    args = ap.parse_args()
    if args.time_method == "scenario":
        SETS.clear()
    seeds = [int(s) for s in args.seeds.split(",")]
    objectives = args.objectives.split(",")
    problems = args.problems.split(",")
    import formsim

    grad = {"restarts": args.restarts, "lr": args.lr}
    print(
        f"formsim {formsim.__file__}, {platform.node()}, trials {args.trials}, sets {SETS}, "
        f"gradient {grad}"
    )
    t_all = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for name in problems:  # compile numba and every JAX runner first
            for obj in objectives:
                warm = Path(tmp) / f"w-{name}-{obj}"
                study(name, PROBLEMS[name], obj, 0, "gradient", 1, warm, restarts=1)
        print(f"warm-up (compilation) {time.perf_counter() - t0:.1f} s")
        for name in problems:
            for obj in objectives:
                for seed in seeds:
                    got = {}
                    for method in ("optuna", "gradient"):
                        out = Path(tmp) / f"{name}-{obj}-{seed}-{method}"
                        kw = grad if method == "gradient" else {}
                        got[method] = study(
                            name, PROBLEMS[name], obj, seed, method, args.trials, out, **kw
                        )
                    (tv, _, tw), (gv, gr, gw) = got["optuna"], got["gradient"]
                    best_t, best_g = float(tv.min()), float(gv.min())
                    target = max(best_t, best_g)
                    n_t, n_g = reached(tv, target), reached(gv, target)
                    row = {
                        "problem": name,
                        "objective": obj,
                        "seed": seed,
                        "tpe_best": best_t,
                        "gradient_best": best_g,
                        "target": target,
                        "tpe_trials": n_t,
                        "gradient_trials": n_g,
                        "gradient_jax_runs": None if n_g is None else int(gr[n_g - 1]),
                        "gradient_trials_to_tpe_best": reached(gv, best_t),
                        "tpe_trials_to_gradient_best": reached(tv, best_g),
                        "tpe_wall_s": tw,
                        "gradient_wall_s": gw,
                        "gradient_jax_runs_total": int(gr[-1]),
                    }
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    print(f"total {time.perf_counter() - t_all:.1f} s")
    head = (
        "| problem | objective | seed | TPE best | gradient best | target | TPE trials "
        "(numba runs) | gradient trials (numba runs) + JAX runs | gradient to TPE's best "
        "| TPE to gradient's best | wall TPE / gradient (s) |"
    )
    print()
    print(head)
    print("|" + "---|" * 11)

    def n(v):
        return "not reached" if v is None else str(v)

    for r in rows:
        print(
            f"| {r['problem']} | {r['objective']} | {r['seed']} | {r['tpe_best']:.4g} | "
            f"{r['gradient_best']:.4g} | {r['target']:.4g} | {n(r['tpe_trials'])} | "
            f"{n(r['gradient_trials'])} + {n(r['gradient_jax_runs'])} | "
            f"{n(r['gradient_trials_to_tpe_best'])} | {n(r['tpe_trials_to_gradient_best'])} | "
            f"{r['tpe_wall_s']:.1f} / {r['gradient_wall_s']:.1f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()

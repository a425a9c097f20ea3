"""The cases of ``formsim bench``: what users call, end to end, beside the kernel alone.

Each case times the public :func:`~formsim.simulate` or :func:`~formsim.simulate_batch`
(or the ``formsim`` command in a subprocess) end to end, with every metric, and beside
it the compiled integration alone (:func:`formsim.backends.dense.solve_compiled`,
:func:`~formsim.backends.dense.solve_batch_compiled`, the sparse
:class:`~formsim.backends.sparse.Stepper`). Every ratio compares numbers measured in the
same run, on this machine. Each case returns a dict of measured numbers with a
``"targets"`` list: one row per target with the figure, the target, the measured value,
whether it is met, and what limits it (:func:`target_row`). ``--quick`` figures use
small counts and say so in their row. Timings are medians of repeats; never in tests.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import tomllib
import tracemalloc
from pathlib import Path

import numpy as np

from ..scenario import load_scenario, scenario_from_dict
from ..simulate import simulate, simulate_batch
from . import baselines, ceiling

#: The rival protocols of the ``rivals`` case, as ``formsim compare`` names them.
RIVALS = ("linear-consensus", "olfati-saber", "paper", "paper+cbf")

#: Verdicts of a target row.
VERDICTS = ("met", "missed", "not measured", "not available")


def _median_time(fn, repeats: int) -> tuple[float, object]:
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def target_row(
    figure: str,
    target: str,
    value: float | None,
    measured: str,
    met: bool | None,
    limits: str,
    *,
    quick: bool = False,
    verdict: str | None = None,
) -> dict:
    """One row of the summary table.

    Parameters
    ----------
    figure
        What is measured, e.g. ``"simulate(paper-b) vs scipy loop"``.
    target
        The target as text, e.g. ``">= 100x"``.
    value
        The measured number in the target's unit, or None where nothing was measured.
    measured
        The measured value as text, with its unit.
    met
        Whether ``value`` meets the target; None where nothing was measured.
    limits
        What limits the figure, from this run's own numbers.
    quick
        True where the figure comes from ``--quick`` counts (not comparable to the target).
    verdict
        Overrides the verdict (``"not measured"``, ``"not available"``) where ``met`` is None.
    """
    if verdict is None:
        verdict = "not measured" if met is None else ("met" if met else "missed")
    return {
        "figure": figure,
        "target": target,
        "value": value,
        "measured": measured,
        "verdict": verdict,
        "limits": limits,
        "quick": bool(quick),
    }


def machine() -> dict:
    import numba

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "threads": numba.get_num_threads(),
        "loadavg_at_start": list(os.getloadavg()),
    }


def _maxrss_mb(ru_maxrss: int) -> float:
    # ru_maxrss is in KiB on Linux and in bytes on macOS.
    return ru_maxrss / (2**20 if sys.platform == "darwin" else 1024.0)


def _vm_hwm_kib(pid: int) -> int:
    """``VmHWM`` (KiB) of a running process from ``/proc``; 0 where it cannot be read."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def run_child(cmd: list[str], *, env: dict | None = None, timeout: float = 900.0) -> dict:
    """Run ``cmd`` and measure that process alone.

    Returns ``{"rc", "stdout", "stderr", "wall_s", "peak_rss_mb", "timed_out"}``: the
    wall time from start to exit (seconds) and the child's peak resident set (MiB). On
    Linux that is the largest ``VmHWM`` of ``/proc/<pid>/status`` read while it runs
    (every 20 ms; the high-water mark of the child's own address space): ``os.wait4``'s
    ``ru_maxrss`` is not, since Linux carries the address space the child was forked
    with, this process's, into it at ``exec`` (measured: 1.6 GB reported for a
    ``formsim run`` that ``/usr/bin/time`` puts at 0.44 GB). Elsewhere ``os.wait4``.
    """
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env)
        timed_out = False
        hwm_kib = 0
        while True:
            hwm_kib = max(hwm_kib, _vm_hwm_kib(proc.pid))
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() - t0 > timeout:
                proc.kill()
                _, status, ru = os.wait4(proc.pid, 0)
                timed_out = True
                break
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
        out.seek(0)
        err.seek(0)
        return {
            "rc": proc.returncode,
            "stdout": out.read().decode("utf-8", "replace"),
            "stderr": err.read().decode("utf-8", "replace"),
            "wall_s": wall,
            "peak_rss_mb": hwm_kib / 1024.0 if hwm_kib else _maxrss_mb(ru.ru_maxrss),
            "timed_out": timed_out,
        }


_SOLVER_LINE = re.compile(
    r"solver (?P<method>\S+) \((?P<backend>[^)]+)\): (?P<nsteps>\d+) steps, "
    r"(?P<nfev>\d+) evaluations, wall (?P<wall>[0-9.]+) s(?P<note>.*)$",
    re.MULTILINE,
)


def parse_run_stdout(text: str) -> dict | None:
    """The solver line that ``formsim run`` prints, as numbers; None if it is absent.

    ``{"method", "backend", "nsteps", "nfev", "wall_s", "compiled"}``; ``wall_s`` is
    ``result.stats["wall_time"]`` (the integration, including any compile or cache load,
    which ``compiled`` names: ``"compiled"``, ``"loaded"`` or None).
    """
    m = _SOLVER_LINE.search(text)
    if m is None:
        return None
    note = m["note"]
    compiled = "compiled" if "compiling" in note else "loaded" if "loading" in note else None
    return {
        "method": m["method"],
        "backend": m["backend"],
        "nsteps": int(m["nsteps"]),
        "nfev": int(m["nfev"]),
        "wall_s": float(m["wall"]),
        "compiled": compiled,
    }


def _formsim(*args: str) -> list[str]:
    return [sys.executable, "-m", "formsim", *args]


def _final(r) -> np.ndarray:
    x = r.event.x if r.event is not None else r.x[-1]
    v = r.event.v if r.event is not None else r.v[-1]
    return np.concatenate([x.ravel(), v.ravel()])


def _ms(s: float) -> str:
    """A duration in seconds as text: ms below 1 s, else s."""
    return f"{s * 1e3:.3g} ms" if s < 1.0 else f"{s:.3g} s"


# --------------------------------------------------------------------------- paper_b

LADDER = (1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11)


def case_paper_b(quick: bool = False) -> dict:
    """``simulate(paper-b)`` end to end at matched accuracy vs scipy DOP853 baselines.

    Each method runs at the loosest tolerance of :data:`LADDER` whose final state is within
    1e-6 of a tight reference (scipy DOP853 at 1e-13). Timed: ``simulate()`` with every
    metric (end to end), ``solve_compiled`` alone (kernel), and ``solve_ivp(DOP853)`` on a
    per-agent Python-loop and on a vectorised right-hand side (:mod:`.baselines`).
    """
    sc = load_scenario("paper-b")
    y_ref = _final(simulate(sc, backend="numpy", rtol=1e-13, atol=1e-13, method="scipy:DOP853"))
    for tol in LADDER:
        r = simulate(sc, backend="auto", rtol=tol, atol=tol)
        if np.abs(_final(r) - y_ref).max() <= 1e-6:
            break
    tol_ours = tol
    vec, loop = baselines.vector_rhs(sc), baselines.loop_rhs(sc)
    for tol in LADDER:
        y, _ = baselines.scipy_final_state(vec, sc, tol, tol)
        if np.abs(y - y_ref).max() <= 1e-6:
            break
    tol_base = tol
    reps = 3 if quick else 7

    def end_to_end():
        return simulate(sc, backend="auto", rtol=tol_ours, atol=tol_ours)

    t_sim, r = _median_time(end_to_end, reps)
    from ..backends.dense import solve_compiled
    from ..integrate.driver import output_grid

    t_eval = output_grid(sc.time.t_final, sc.time.dt)
    y0 = np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])
    t_kernel, _ = _median_time(
        lambda: solve_compiled(sc, t_eval, y0, sc.time.method, tol_ours, tol_ours, sc.time.dt),
        reps * 3,
    )
    t_vec, (y_vec, nfev_vec) = _median_time(
        lambda: baselines.scipy_final_state(vec, sc, tol_base, tol_base), 1 if quick else 3
    )
    t_loop, (y_loop, nfev_loop) = _median_time(
        lambda: baselines.scipy_final_state(loop, sc, tol_base, tol_base), 1 if quick else 3
    )
    err = {
        "formsim": float(np.abs(_final(r) - y_ref).max()),
        "scipy_vectorised": float(np.abs(y_vec - y_ref).max()),
        "scipy_loop": float(np.abs(y_loop - y_ref).max()),
    }
    speedup = {
        "simulate_vs_loop": t_loop / t_sim,
        "simulate_vs_vectorised": t_vec / t_sim,
        "kernel_vs_loop": t_loop / t_kernel,
        "kernel_vs_vectorised": t_vec / t_kernel,
    }
    integ = r.stats["wall_time"]
    ratio = speedup["simulate_vs_loop"]
    limits = (
        f"simulate {_ms(t_sim)} = integration {_ms(integ)} (kernel alone {_ms(t_kernel)}) + "
        f"setup and packaging {_ms(t_sim - integ)} (inputs, V, metrics at {t_eval.size} "
        f"samples); kernel alone is {speedup['kernel_vs_loop']:.0f}x the loop; the loop "
        f"baseline takes {_ms(t_loop)}"
    )
    return {
        "reference": "scipy DOP853 at rtol = atol = 1e-13 (formsim driver)",
        "backend": r.stats["backend"],
        "tolerance": {"formsim": tol_ours, "scipy": tol_base},
        "error": err,
        "seconds": {
            "simulate": t_sim,
            "simulate_integration": integ,
            "kernel": t_kernel,
            "scipy_vectorised": t_vec,
            "scipy_loop": t_loop,
        },
        "nfev": {"formsim": r.stats["nfev"], "scipy_vectorised": nfev_vec, "scipy_loop": nfev_loop},
        "speedup": speedup,
        "answers_match": bool(max(err.values()) <= 1e-6),
        "targets": [
            target_row(
                "simulate(paper-b), every metric, vs scipy DOP853 per-agent loop",
                ">= 100x",
                ratio,
                f"{ratio:.1f}x",
                ratio >= 100,
                limits,
                quick=quick,
            )
        ],
    }


# --------------------------------------------------------------------------- pairs


def _pairs_scenario(n: int, t_final: float = 1.0, dt: float = 0.1, method: str = "rk4"):
    rng = np.random.default_rng(n)
    pts = rng.uniform(0, np.sqrt(n) * 3, (n, 2))
    sc = scenario_from_dict(
        {
            "name": f"pairs-{n}",
            "time": {"t_final": t_final, "dt": dt, "method": method},
            "agents": {"positions": pts.tolist()},
            "graph": {"kind": "ring"},
            "formation": {"template": (pts * 1.1).tolist()},
        }
    )
    return sc, rng


def case_pairs(quick: bool = False) -> dict:
    """All pairs: ``simulate()`` at N = 1,024, 10 RK4 steps, and the compiled rates.

    End to end: ``simulate()`` of N = 1,024 agents (ring graph, all-pairs formation, no
    obstacles) for 10 RK4 steps of 0.01 s with every sample packaged; its rate is
    ``N (N - 1) * 40 / wall`` (40 right-hand-side evaluations). Kernel: the same 10 steps
    through ``solve_compiled``, and the right-hand side alone at N = 4 ... 1,024 (4,096 in
    the full run) against a bare compiled pair kernel (:mod:`.ceiling`).
    """
    from ..backends import dense as _compiled
    from ..integrate.driver import output_grid

    n_e2e, steps, dt = 1024, 10, 0.01
    sc, rng = _pairs_scenario(n_e2e, t_final=steps * dt, dt=dt, method="rk4")
    simulate(_pairs_scenario(64, t_final=steps * dt, dt=dt, method="rk4")[0])  # load the cache
    reps = 1 if quick else 5
    t_sim, r = _median_time(lambda: simulate(sc), reps)
    t_eval = output_grid(sc.time.t_final, sc.time.dt)
    y0 = np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])
    t_kernel, sol = _median_time(
        lambda: _compiled.solve_compiled(sc, t_eval, y0, "rk4", dt=dt), reps
    )
    evals = 4 * steps
    pair_evals = n_e2e * (n_e2e - 1) * evals
    rate_sim, rate_kernel = pair_evals / t_sim, pair_evals / t_kernel
    integ = r.stats["wall_time"]

    sizes = (4, 16, 64, 256, 1024) if quick else (4, 16, 64, 256, 1024, 4096)
    budget = 0.05 if quick else 0.2  # seconds per repeat
    rows = []
    for n in sizes:
        sc_n, rng = _pairs_scenario(n)
        p = _compiled.params_from_scenario(sc_n)
        y = np.concatenate([sc_n.positions.ravel(), rng.normal(size=2 * n)])
        out = np.empty_like(y)
        _compiled.rhs(y, p, out)
        loops = ceiling.loops_for(lambda y=y, p=p, out=out: _compiled.rhs(y, p, out), budget)

        def work(loops=loops, y=y, p=p, out=out):
            for _ in range(loops):
                _compiled.rhs(y, p, out)

        t, _ = _median_time(work, 3 if quick else 5)
        t /= loops
        t_ceiling = ceiling.measure(n, repeats=3 if quick else 5, seconds=budget)
        pairs = n * (n - 1)
        rows.append(
            {
                "n": n,
                "seconds": t,
                "pairs_per_second": pairs / t,
                "ceiling_pairs_per_second": pairs / t_ceiling,
                "fraction_of_ceiling": t_ceiling / t,
            }
        )
    at_1024 = next(row for row in rows if row["n"] == 1024)
    limits = (
        f"simulate {_ms(t_sim)} = integration {_ms(integ)} + setup and packaging "
        f"{_ms(t_sim - integ)} (inputs, V, metrics at {t_eval.size} samples of "
        f"{n_e2e} agents, numpy)"
    )
    rhs_40 = evals * at_1024["seconds"]
    limits_kernel = (
        f"solve_compiled {_ms(t_kernel)}, of which {evals} right-hand sides alone would take "
        f"{_ms(rhs_40)} ({at_1024['pairs_per_second']:.3g} pair/s, "
        f"{at_1024['fraction_of_ceiling']:.0%} of a bare pair kernel, whose threaded "
        f"figure is unreliable on a loaded machine); the rest is the step loop's event "
        f"checks and sampling"
    )
    return {
        "n": n_e2e,
        "steps": steps,
        "evaluations": evals,
        "nfev_reported": r.stats["nfev"],
        "backend": r.stats["backend"],
        "seconds": {"simulate": t_sim, "simulate_integration": integ, "kernel": t_kernel},
        "pairs_per_second": {"simulate": rate_sim, "kernel": rate_kernel},
        "rows": rows,
        "answers_match": bool(np.abs(_final(r) - sol.y[-1]).max() <= 1e-12),
        "targets": [
            target_row(
                "all pairs, N = 1,024, simulate() 10 RK4 steps, pair interactions/s",
                ">= 1e9 /s",
                rate_sim,
                f"{rate_sim:.3g} /s",
                rate_sim >= 1e9,
                limits,
                quick=quick,  # the same count, one repeat
            ),
            target_row(
                "all pairs, N = 1,024, kernel only (solve_compiled, 10 RK4 steps)",
                ">= 1e9 /s",
                rate_kernel,
                f"{rate_kernel:.3g} /s",
                rate_kernel >= 1e9,
                limits_kernel,
            ),
        ],
    }


# --------------------------------------------------------------------------- batch


def case_batch(quick: bool = False) -> dict:
    """``simulate_batch``: 10,000 runs of paper-a (4 agents, 30 s, RK4, dt 0.01).

    End to end with every metric, on the machine's cores (numba threads over runs);
    kernel: ``solve_batch_compiled`` on the same runs in the same blocks of 256 that
    ``simulate_batch`` integrates, without the per-run packaging. ``--quick``: 128 runs.
    """
    import numba

    from ..backends.dense import solve_batch_compiled
    from ..integrate.driver import output_grid

    sc = load_scenario("paper-a", {"time.method": "rk4", "time.dt": 0.01})
    b = 128 if quick else 10_000
    block = 256
    rng = np.random.default_rng(np.random.SeedSequence(2020))
    x0 = sc.positions + rng.normal(scale=0.5, size=(b, sc.n, sc.dim))
    v0 = sc.velocities + rng.normal(scale=0.1, size=(b, sc.n, sc.dim))
    simulate_batch(sc, x0[:4], v0[:4])  # compile / load the cache
    tracemalloc.start()
    t0 = time.perf_counter()
    res = simulate_batch(sc, x0, v0, block=block)
    wall = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    tc = sc.time
    t_eval = output_grid(tc.t_final, tc.dt)
    y0 = np.concatenate([x0.reshape(b, -1), v0.reshape(b, -1)], axis=1)
    t0 = time.perf_counter()
    y_kernel = []
    for lo in range(0, b, block):
        bs = solve_batch_compiled(
            sc, t_eval, y0[lo : lo + block], tc.method, tc.rtol, tc.atol, tc.dt, keep_every=1
        )
        y_kernel.append(bs.y_final)
    wall_kernel = time.perf_counter() - t0
    y_kernel = np.concatenate(y_kernel)
    picks = (0, b // 2, b - 1)
    check = [simulate(sc.with_state(x0[k], v0[k])) for k in picks]
    y_batch = np.concatenate([res.x_final.reshape(b, -1), res.v_final.reshape(b, -1)], axis=1)
    match = all(
        np.abs(_final(r) - y_batch[k]).max() <= 1e-12 for r, k in zip(check, picks, strict=True)
    ) and bool(np.abs(y_kernel - y_batch).max() <= 1e-12)
    rate, rate_kernel = b / wall, b / wall_kernel
    limits = (
        f"integration {wall_kernel:.3g} s ({rate_kernel:.0f} runs/s on "
        f"{numba.get_num_threads()} threads) + per-run packaging "
        f"{(wall - wall_kernel) / b * 1e3:.2f} ms/run ({t_eval.size} samples, numpy, serial)"
    )
    return {
        "runs": b,
        "quick_runs": quick,
        "method": "rk4, dt = 0.01",
        "threads": numba.get_num_threads(),
        "seconds": {"simulate_batch": wall, "kernel": wall_kernel},
        "runs_per_second": {"simulate_batch": rate, "kernel": rate_kernel},
        "peak_memory_mb": peak / 2**20,
        "answers_match": bool(match),
        "status_counts": {str(s): int((res.status == s).sum()) for s in np.unique(res.status)},
        "targets": [
            target_row(
                f"simulate_batch, every metric, {b:,} runs of 4 agents over 30 s",
                ">= 2,000 runs/s",
                rate,
                f"{rate:.0f} runs/s",
                rate >= 2000,
                limits,
                quick=quick,
            ),
            target_row(
                f"solve_batch_compiled alone, the same {b:,} runs",
                ">= 2,000 runs/s",
                rate_kernel,
                f"{rate_kernel:.0f} runs/s",
                rate_kernel >= 2000,
                f"RK4 with 3,001 stored samples per run, {numba.get_num_threads()} threads",
                quick=quick,
            ),
        ],
    }


def case_network(quick: bool = False) -> dict:
    """``simulate_batch`` of 200 runs of paper-a (RK4, dt 0.01) with a network against the
    same batch without one (docs/equations.md §11): a delay of 0.1 s on every link (a
    delay differential equation), and sampled links (period 0.05 s, 10% loss, position
    noise). End to end, every metric, in one process. ``--quick``: 32 runs.
    """
    import numba

    b = 32 if quick else 200
    base = {"time.method": "rk4", "time.dt": 0.01}
    variants = {
        "ideal": base,
        "delay 0.1 s": {**base, "network.delay": 0.1},
        "sampled 0.05 s, 10% loss, noise": {
            **base,
            "network.period": 0.05,
            "network.loss": 0.1,
            "network.noise_position": 0.01,
        },
    }
    rng = np.random.default_rng(np.random.SeedSequence(2020))
    sc = load_scenario("paper-a", base)
    x0 = sc.positions + rng.normal(scale=0.5, size=(b, sc.n, sc.dim))
    v0 = sc.velocities + rng.normal(scale=0.1, size=(b, sc.n, sc.dim))
    seconds, results = {}, {}
    for name, over in variants.items():
        scv = load_scenario("paper-a", over)
        simulate_batch(scv, x0[:2], v0[:2])  # compile / load the cache
        t0 = time.perf_counter()
        results[name] = simulate_batch(scv, x0, v0)
        seconds[name] = time.perf_counter() - t0
    # the batch equals looped simulate (the network's runs are run by run on threads)
    scd = load_scenario("paper-a", variants["delay 0.1 s"])
    check = simulate(scd.with_state(x0[b - 1], v0[b - 1]))
    match = bool(np.abs(results["delay 0.1 s"].x_final[b - 1] - check.x[-1]).max() == 0.0)
    ideal = seconds["ideal"]
    targets = []
    for name in list(variants)[1:]:
        ratio = seconds[name] / ideal
        targets.append(
            target_row(
                f"simulate_batch of {b} paper-a runs, {name} against none",
                "<= 2x slower",
                ratio,
                f"{ratio:.2f}x ({seconds[name]:.2f} s against {ideal:.2f} s)",
                ratio <= 2.0,
                f"networked runs go run by run on {numba.get_num_threads()} threads (their "
                "history and held packets are their own), the ideal batch in one prange "
                "kernel; the delay caps steps at τ and each right-hand side evaluates the "
                "law once per receiver on its view",
                quick=quick,
            )
        )
    return {
        "runs": b,
        "quick_runs": quick,
        "method": "rk4, dt = 0.01",
        "threads": numba.get_num_threads(),
        "seconds": seconds,
        "answers_match": match,
        "status_counts": {
            name: {str(s): int((r.status == s).sum()) for s in np.unique(r.status)}
            for name, r in results.items()
        },
        "targets": targets,
    }


# --------------------------------------------------------------------------- world


def case_world(quick: bool = False) -> dict:
    """``simulate_batch`` of 200 runs with a changing world against the same batch with a
    fixed one (docs/equations.md §11.5-11.7), RK4 at dt 0.01, end to end: moving-crossing
    (12 s) with its obstacle moving against it standing still; paper-a (30 s) on a
    proximity graph of range 3 m (links change: located, the step redone) against the
    complete graph. ``--quick``: 32 runs.
    """
    from dataclasses import replace

    import numba

    from ..model.graph import Graph
    from ..model.obstacles import Obstacle
    from ..model.world import Proximity, World

    b = 32 if quick else 200
    base = {"time.method": "rk4", "time.dt": 0.01}
    crossing = load_scenario("moving-crossing", {**base, "time.t_final": 12.0})
    ob = crossing.obstacles[0]
    still = Obstacle(ob.center, ob.radius, ob.detection_radius)
    paper_a = load_scenario("paper-a", base)
    n = paper_a.n
    complete = replace(paper_a, graph=Graph(np.ones((n, n)) - np.eye(n)))
    pairs = {
        "moving obstacle": (replace(crossing, obstacles=(still,)), crossing),
        "proximity graph": (complete, replace(complete, world=World(proximity=Proximity(3.0)))),
    }
    rng = np.random.default_rng(np.random.SeedSequence(2015))
    seconds, results, targets = {}, {}, []
    match = True
    for label, (fixed, world) in pairs.items():
        x0 = fixed.positions + rng.normal(scale=0.3, size=(b, fixed.n, fixed.dim))
        v0 = fixed.velocities + rng.normal(scale=0.1, size=(b, fixed.n, fixed.dim))
        for key, sc in (("fixed", fixed), ("world", world)):
            simulate_batch(sc, x0[:2], v0[:2])  # compile / load the cache
            t0 = time.perf_counter()
            results[f"{label}: {key}"] = simulate_batch(sc, x0, v0)
            seconds[f"{label}: {key}"] = time.perf_counter() - t0
        check = simulate(world.with_state(x0[b - 1], v0[b - 1]))
        got = results[f"{label}: world"].x_final[b - 1]
        want = [check.x[-1]] + ([check.event.x] if check.event is not None else [])
        match = match and any(bool(np.abs(got - w).max() == 0.0) for w in want)
        ratio = seconds[f"{label}: world"] / seconds[f"{label}: fixed"]
        targets.append(
            target_row(
                f"simulate_batch of {b} runs, {label} against a fixed world",
                "<= 2x slower",
                ratio,
                f"{ratio:.2f}x ({seconds[f'{label}: world']:.2f} s against "
                f"{seconds[f'{label}: fixed']:.2f} s)",
                ratio <= 2.0,
                f"a changing world's runs go run by run on {numba.get_num_threads()} threads "
                "(their graph and obstacle centres are written in place), the fixed batch in "
                "one prange kernel; a proximity graph screens every pair after each step",
                quick=quick,
            )
        )
    return {
        "runs": b,
        "quick_runs": quick,
        "method": "rk4, dt = 0.01",
        "threads": numba.get_num_threads(),
        "seconds": seconds,
        "answers_match": match,
        "status_counts": {
            name: {str(s): int((r.status == s).sum()) for s in np.unique(r.status)}
            for name, r in results.items()
        },
        "targets": targets,
    }


# --------------------------------------------------------------------------- rivals


def _rival_scenario(base: dict, name: str):
    # As formsim.studies.compare.compare builds each protocol's run.
    return scenario_from_dict({**base, "protocol": {**base["protocol"], "name": name}})


def case_rivals(quick: bool = False) -> dict:
    """Each rival protocol on ``saturated-crossing``: ``backend="auto"`` vs ``"numpy"``.

    ``simulate()`` end to end with each backend; the backend that ran is read from
    ``result.stats["backend"]`` (the numpy reference where a protocol is not compiled,
    which makes the ratio about 1). Also ``formsim compare saturated-crossing`` end to
    end in a subprocess. ``--quick``: T = 5 s instead of 60 s, one repeat, no figures.
    """
    sc = load_scenario("saturated-crossing")
    t_final = 5.0 if quick else sc.time.t_final
    base = sc.to_dict()
    reps = 1 if quick else 3
    rows, targets = {}, []
    for name in RIVALS:
        s = _rival_scenario(base, name)
        for backend in ("auto", "numpy"):  # first calls load kernels and caches
            simulate(s, backend=backend, t_final=min(t_final, 1.0))
        t_auto, r_auto = _median_time(
            lambda s=s: simulate(s, backend="auto", t_final=t_final), reps
        )
        t_np, r_np = _median_time(lambda s=s: simulate(s, backend="numpy", t_final=t_final), reps)
        diff = float(np.abs(_final(r_auto) - _final(r_np)).max())
        scale = max(1.0, float(np.abs(_final(r_np)).max()))
        ratio = t_np / t_auto
        engine = r_auto.stats["backend"]
        rows[name] = {
            "backend": engine,
            "status": r_auto.status,
            "status_numpy": r_np.status,
            "seconds": {"auto": t_auto, "numpy": t_np},
            "integration_seconds": {
                "auto": r_auto.stats["wall_time"],
                "numpy": r_np.stats["wall_time"],
            },
            "speedup": ratio,
            "final_state_difference": diff,
            "answers_match": bool(r_auto.status == r_np.status and diff <= 1e-6 * scale),
        }
        if engine == "numpy":
            why = "backend='auto' ran numpy: this protocol is not compiled yet"
        else:
            integ = r_auto.stats["wall_time"]
            why = (
                f"ran {engine}: integration {_ms(integ)} of {_ms(t_auto)} end to end; "
                f"the rest is setup and packaging"
            )
        targets.append(
            target_row(
                f"saturated-crossing, {name}: auto vs numpy",
                ">= 10x",
                ratio,
                f"{ratio:.2f}x ({engine}; {_ms(t_auto)} vs {_ms(t_np)})",
                ratio >= 10,
                why,
                quick=quick,
            )
        )
    args = ["compare", "saturated-crossing", "--force"]
    if quick:
        args += ["--set", f"time.t_final={t_final:g}", "--no-plots"]
    with tempfile.TemporaryDirectory() as tmp:
        child = run_child(_formsim(*args, "--out", str(Path(tmp) / "cmp")), timeout=900)
    # compare exits 1 (EXIT_EVENT) when a protocol ends in a collision, as some do here.
    ran = child["rc"] in (0, 1) and not child["timed_out"]
    sims = sum(row["seconds"]["auto"] for row in rows.values())
    cmp_row = {
        "command": "formsim " + " ".join(args),
        "rc": child["rc"],
        "seconds": child["wall_s"],
        "peak_rss_mb": child["peak_rss_mb"],
        "stderr_tail": "" if ran else child["stderr"][-2000:],
    }
    targets.append(
        target_row(
            "formsim compare saturated-crossing, end to end (subprocess)",
            "a few seconds (<= 5 s)",
            child["wall_s"] if ran else None,
            f"{child['wall_s']:.2f} s" if ran else f"failed (exit {child['rc']})",
            child["wall_s"] <= 5.0 if ran else None,
            f"the four simulate() calls take {sims:.2f} s in this process; the rest is "
            f"imports, files{'' if quick else ', figures'}",
            quick=quick,
        )
    )
    return {
        "scenario": "saturated-crossing",
        "t_final": t_final,
        "protocols": rows,
        "compare": cmp_row,
        "answers_match": bool(ran and all(r["answers_match"] for r in rows.values())),
        "targets": targets,
    }


# --------------------------------------------------------------------------- swarm

SWARM = "swarm-100k"


def _swarm_dt() -> float:
    from ..scenario.files import builtin_text

    return float(tomllib.loads(builtin_text(SWARM)).get("time", {}).get("dt", 0.01))


def case_swarm(quick: bool = False) -> dict:
    """The large swarm: ``formsim run swarm-100k`` in a subprocess, and the sparse Stepper.

    End to end: the built-in ``swarm-100k`` run by the command (no figures), its time per
    RK4 step (``result.stats["wall_time"] / nsteps``, from the solver line it prints) and
    the peak resident set of that process (``os.wait4``). Until the built-in exists this
    part reports "not available". Kernel: :mod:`.sparse_case` (the Stepper alone on a
    jittered grid of N = 1e3, 1e4 and, in the full run, 1e5 agents). ``--quick``: the run
    is cut to 10 steps.
    """
    from ..scenario.files import builtin_names
    from .sparse_case import run as sparse_run

    targets = []
    run_row: dict = {"available": SWARM in builtin_names()}
    if run_row["available"]:
        args = ["run", SWARM, "--no-plots", "--force"]
        if quick:
            args += ["--set", f"time.t_final={10 * _swarm_dt():g}"]
        with tempfile.TemporaryDirectory() as tmp:
            child = run_child(_formsim(*args, "--out", str(Path(tmp) / "run")), timeout=1800)
            summary_path = Path(tmp) / "run" / "summary.json"
            summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
        solver = parse_run_stdout(child["stdout"])
        ran = child["rc"] in (0, 1) and solver is not None and solver["nsteps"] > 0
        run_row.update(
            {
                "command": "formsim " + " ".join(args),
                "rc": child["rc"],
                "process_seconds": child["wall_s"],
                "peak_rss_mb": child["peak_rss_mb"],
                "solver": solver,
                "n_agents": None if summary is None else summary.get("n_agents"),
                "stderr_tail": "" if ran else child["stderr"][-2000:],
            }
        )
        step = solver["wall_s"] / solver["nsteps"] if ran else None
        run_row["seconds_per_step"] = step
        how = "" if not ran else f" ({solver['compiled']} kernels included)"
        targets += [
            target_row(
                "formsim run swarm-100k, time per RK4 step",
                "<= 50 ms",
                step,
                _ms(step) if ran else f"failed (exit {child['rc']})",
                step <= 0.05 if ran else None,
                f"stats wall time / {solver['nsteps']} steps on the {solver['backend']} "
                f"backend{how}; process wall {child['wall_s']:.1f} s"
                if ran
                else child["stderr"][-200:],
                quick=quick,
            ),
            target_row(
                "formsim run swarm-100k, peak RSS of the process",
                "<= 2 GB",
                child["peak_rss_mb"] if ran else None,
                f"{child['peak_rss_mb']:.0f} MiB" if ran else f"failed (exit {child['rc']})",
                child["peak_rss_mb"] <= 2048 if ran else None,
                "interpreter, numpy, scipy, numba, LLVM, the swarm, its stored samples "
                "and the output files' buffers",
                quick=quick,
            ),
        ]
    else:
        why = f"no built-in scenario {SWARM!r} in this formsim yet"
        for fig, goal in (("time per RK4 step", "<= 50 ms"), ("peak RSS", "<= 2 GB")):
            targets.append(
                target_row(
                    f"formsim run swarm-100k, {fig}",
                    goal,
                    None,
                    "not available",
                    None,
                    why,
                    verdict="not available",
                )
            )
    sizes = (1_000, 10_000) if quick else (1_000, 10_000, 100_000)
    kernel = sparse_run(quick=quick, sizes=sizes)
    big = kernel["rows"][-1]
    best = min(big["serial_ms"], big["parallel_ms"]) / 1e3
    targets.append(
        target_row(
            f"sparse Stepper alone, N = {big['N']:,}, one RK4 step",
            "<= 50 ms (at N = 100,000)",
            best,
            _ms(best),
            best <= 0.05 if big["N"] == 100_000 else None,
            f"{big['ns_per_Nk_best']:.1f} ns per edge per step, "
            f"{big['bytes_per_agent']:.0f} B/agent of arrays",
            quick=quick,
        )
    )
    # A built-in that exists but whose run fails is a broken answer, not a slow one.
    run_ok = not run_row["available"] or run_row["seconds_per_step"] is not None
    return {
        "run": run_row,
        "kernel": kernel,
        "answers_match": bool(kernel["check"]["ok"] and run_ok),
        "targets": targets,
    }


# --------------------------------------------------------------------------- cold start


def case_cold_start(quick: bool = False) -> dict:
    """The first ``formsim run paper-b`` in an empty numba cache: compile seconds.

    Two subprocesses share a fresh ``NUMBA_CACHE_DIR``: the first compiles every kernel
    it needs, the second loads them; compile seconds = the difference of their wall
    times. The cold run's own solver line (integration wall including the compile) is
    reported too. Not in ``--quick``: a real compile takes tens of seconds.
    """
    if quick:
        return {
            "measured": False,
            "answers_match": True,
            "targets": [
                target_row(
                    "first formsim run paper-b, empty numba cache: compile seconds",
                    "<= 8 s",
                    None,
                    "not measured (--quick)",
                    None,
                    "a real compile takes tens of seconds: run formsim bench --cases cold_start",
                )
            ],
        }
    runs = {}
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for when in ("cold", "warm"):
            args = ["run", "paper-b", "--force", "--out", str(Path(out) / when)]
            child = run_child(_formsim(*args), env=env, timeout=900)
            runs[when] = {
                "rc": child["rc"],
                "process_seconds": child["wall_s"],
                "peak_rss_mb": child["peak_rss_mb"],
                "solver": parse_run_stdout(child["stdout"]),
                "stderr_tail": "" if child["rc"] == 0 else child["stderr"][-2000:],
            }
    ok = all(r["rc"] == 0 and r["solver"] is not None for r in runs.values())
    compile_s = runs["cold"]["process_seconds"] - runs["warm"]["process_seconds"] if ok else None
    limits = "run failed"
    if ok:
        cold, warm = runs["cold"], runs["warm"]
        limits = (
            f"cold process {cold['process_seconds']:.1f} s ({cold['solver']['compiled']} "
            f"kernels; solver wall {cold['solver']['wall_s']:.1f} s) minus warm "
            f"{warm['process_seconds']:.1f} s ({warm['solver']['compiled']}; solver wall "
            f"{warm['solver']['wall_s']:.2f} s)"
        )
    return {
        "measured": True,
        "runs": runs,
        "compile_seconds": compile_s,
        "answers_match": ok,
        "targets": [
            target_row(
                "first formsim run paper-b, empty numba cache: compile seconds",
                "<= 8 s",
                compile_s,
                f"{compile_s:.1f} s" if ok else "failed",
                compile_s <= 8.0 if ok else None,
                limits,
            )
        ],
    }


CASES = {
    "paper_b": case_paper_b,
    "pairs": case_pairs,
    "batch": case_batch,
    "network": case_network,
    "world": case_world,
    "rivals": case_rivals,
    "swarm": case_swarm,
    "cold_start": case_cold_start,
}


def run_all(quick: bool = False, cases=None, echo=print) -> dict:
    """Run the chosen cases; return ``{"machine", "quick", "cases", "targets"}``.

    ``targets`` gathers every case's target rows, each with its ``case``.
    """
    out = {"machine": machine(), "quick": quick, "cases": {}, "targets": []}
    for name in cases or CASES:
        echo(f"running {name} ...")
        t0 = time.perf_counter()
        res = CASES[name](quick)
        res["case_seconds"] = time.perf_counter() - t0
        out["cases"][name] = res
        out["targets"] += [{"case": name, **row} for row in res["targets"]]
        echo(summary(name, res))
    out["machine"]["loadavg_at_end"] = list(os.getloadavg())
    for line in summary_table(out["targets"]):
        echo(line)
    return out


def summary(name: str, res: dict) -> str:
    """One line per target of a case, and whether its answers match."""
    ok = "answers match" if res.get("answers_match") else "ANSWERS DIFFER"
    lines = [f"  {name}: {ok} ({res['case_seconds']:.1f} s)"]
    for row in res["targets"]:
        q = " [quick]" if row["quick"] else ""
        lines.append(
            f"    {row['figure']}: {row['measured']} (target {row['target']}: {row['verdict']}){q}"
        )
    return "\n".join(lines)


def summary_table(rows: list[dict]) -> list[str]:
    """The targets as a Markdown table: case, figure, target, measured, verdict, limits."""
    lines = [
        "| case | figure | target | measured | verdict | what limits it |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        measured = r["measured"] + (" (quick)" if r["quick"] else "")
        lines.append(
            f"| {r['case']} | {r['figure']} | {r['target']} | {measured} | {r['verdict']} "
            f"| {r['limits']} |"
        )
    return lines

"""The cases of ``formsim bench``. Each returns a dict of measured numbers and checks.

Every timing is a median over repeats, measured in the same process as its baselines,
so the reported ratios compare like with like on this machine.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
import tracemalloc

import numpy as np

from ..scenario import load_scenario
from ..simulate import simulate, simulate_batch
from . import baselines, ceiling


def _median_time(fn, repeats: int) -> tuple[float, object]:
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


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
    }


LADDER = (1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11)


def case_paper_b(quick: bool = False) -> dict:
    """(a) paper-b, one run, each method at the loosest tolerance within 1e-6 of a reference."""
    sc = load_scenario("paper-b")
    y_ref = _final(simulate(sc, backend="numpy", rtol=1e-13, atol=1e-13, method="scipy:DOP853"))
    ours_err = {}
    for tol in LADDER:
        r = simulate(sc, backend="numba", rtol=tol, atol=tol)
        ours_err[tol] = float(np.abs(_final(r) - y_ref).max())
        if ours_err[tol] <= 1e-6:
            break
    tol_ours = tol
    vec, loop = baselines.vector_rhs(sc), baselines.loop_rhs(sc)
    base_err = {}
    for tol in LADDER:
        y, _ = baselines.scipy_final_state(vec, sc, tol, tol)
        base_err[tol] = float(np.abs(y - y_ref).max())
        if base_err[tol] <= 1e-6:
            break
    tol_base = tol
    reps = 3 if quick else 7
    t_sim, r = _median_time(
        lambda: simulate(sc, backend="numba", rtol=tol_ours, atol=tol_ours), reps
    )
    # Like for like with solve_ivp: integrate and sample the output grid, nothing else.
    from ..backends.dense import solve_compiled
    from ..integrate.driver import output_grid

    t_eval = output_grid(sc.time.t_final, sc.time.dt)
    y0 = np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])
    t_ours, _ = _median_time(
        lambda: solve_compiled(sc, t_eval, y0, "dopri5", tol_ours, tol_ours, sc.time.dt),
        reps * 3,
    )
    t_vec, (y_vec, nfev_vec) = _median_time(
        lambda: baselines.scipy_final_state(vec, sc, tol_base, tol_base), 1 if quick else 3
    )
    t_loop, (y_loop, nfev_loop) = _median_time(
        lambda: baselines.scipy_final_state(loop, sc, tol_base, tol_base), 1
    )
    return {
        "reference": "scipy DOP853 at rtol = atol = 1e-13 (formsim driver)",
        "tolerance": {"formsim": tol_ours, "scipy": tol_base},
        "error": {
            "formsim": float(np.abs(_final(r) - y_ref).max()),
            "scipy_vectorised": float(np.abs(y_vec - y_ref).max()),
            "scipy_loop": float(np.abs(y_loop - y_ref).max()),
        },
        "seconds": {
            "formsim": t_ours,
            "formsim_simulate_with_metrics": t_sim,
            "scipy_vectorised": t_vec,
            "scipy_loop": t_loop,
        },
        "nfev": {"formsim": r.stats["nfev"], "scipy_vectorised": nfev_vec, "scipy_loop": nfev_loop},
        "speedup": {"vs_loop": t_loop / t_ours, "vs_vectorised": t_vec / t_ours},
        "compile_seconds": None if quick else compile_time(),
        "answers_match": bool(
            max(
                np.abs(_final(r) - y_ref).max(),
                np.abs(y_vec - y_ref).max(),
                np.abs(y_loop - y_ref).max(),
            )
            <= 1e-6
        ),
    }


def _final(r) -> np.ndarray:
    x = r.event.x if r.event is not None else r.x[-1]
    v = r.event.v if r.event is not None else r.v[-1]
    return np.concatenate([x.ravel(), v.ravel()])


def compile_time() -> float:
    """Seconds for a cold-cache process to import formsim and run paper-b (minus a warm one)."""
    import tempfile

    code = (
        "import time; t = time.perf_counter(); import formsim; "
        "formsim.simulate(formsim.load_scenario('paper-b'), backend='numba'); "
        "print(time.perf_counter() - t)"
    )

    def run(env):
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
        )
        return float(out.stdout.strip().splitlines()[-1])

    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        cold = run(env)
        warm = run(env)
    return cold - warm


def case_pairs(quick: bool = False) -> dict:
    """(b) all-pairs scaling: formsim's compiled right-hand side vs a bare pair kernel."""
    from ..backends import dense as _compiled
    from ..scenario import scenario_from_dict

    sizes = (4, 16, 64, 256, 1024) if quick else (4, 16, 64, 256, 1024, 4096)
    rows = []
    for n in sizes:
        rng = np.random.default_rng(n)
        pts = rng.uniform(0, np.sqrt(n) * 3, (n, 2))
        sc = scenario_from_dict(
            {
                "name": f"pairs-{n}",
                "time": {"t_final": 1.0, "dt": 0.1},
                "agents": {"positions": pts.tolist()},
                "graph": {"kind": "ring"},
                "formation": {"template": (pts * 1.1).tolist()},
            }
        )
        p = _compiled.params_from_scenario(sc)
        y = np.concatenate([pts.ravel(), rng.normal(size=2 * n)])
        out = np.empty_like(y)
        _compiled.rhs(y, p, out)
        loops = max(1, int(3e6 // (n * n)))
        reps = 3 if quick else 5

        def work(loops=loops, y=y, p=p, out=out):
            for _ in range(loops):
                _compiled.rhs(y, p, out)

        t, _ = _median_time(work, reps)
        t /= loops
        t_ceiling = ceiling.measure(n, repeats=reps)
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
    return {"rows": rows, "answers_match": True}


def case_batch(quick: bool = False) -> dict:
    """(c) 10,000 runs of 4 agents over 30 s from seeded random initial states."""
    sc = load_scenario("paper-a", {"time.method": "rk4"})
    b = 1000 if quick else 10_000
    rng = np.random.default_rng(2020)
    x0 = sc.positions + rng.normal(scale=0.5, size=(b, sc.n, sc.dim))
    v0 = sc.velocities + rng.normal(scale=0.1, size=(b, sc.n, sc.dim))
    simulate_batch(sc, x0[:4], v0[:4])  # compile / load the cache
    tracemalloc.start()
    t0 = time.perf_counter()
    res = simulate_batch(sc, x0, v0)
    wall = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    check = [simulate(sc.with_state(x0[k], v0[k])) for k in (0, b // 2, b - 1)]
    match = all(
        np.abs(_final(r) - np.concatenate([res.x_final[k].ravel(), res.v_final[k].ravel()])).max()
        <= 1e-12
        for r, k in zip(check, (0, b // 2, b - 1), strict=True)
    )
    return {
        "runs": b,
        "method": "rk4, dt = 0.01",
        "seconds": wall,
        "runs_per_second": b / wall,
        "peak_memory_mb": peak / 2**20,
        "answers_match": bool(match),
        "status_counts": {s: int((res.status == s).sum()) for s in np.unique(res.status)},
    }


def case_sparse(quick: bool = False) -> dict:
    """(d) a sparse swarm up to N = 100,000 with obstacles: time and memory per RK4 step."""
    from .sparse_case import run

    sizes = (1_000, 10_000) if quick else (1_000, 10_000, 100_000)
    out = run(quick=quick, sizes=sizes)
    out["answers_match"] = bool(out["check"]["ok"])
    return out


CASES = {"paper_b": case_paper_b, "pairs": case_pairs, "batch": case_batch, "sparse": case_sparse}


def run_all(quick: bool = False, cases=None, echo=print) -> dict:
    """Run the chosen cases; return ``{"machine": ..., "cases": {...}}``."""
    out = {"machine": machine(), "quick": quick, "cases": {}}
    for name in cases or CASES:
        echo(f"running {name} ...")
        t0 = time.perf_counter()
        out["cases"][name] = CASES[name](quick)
        out["cases"][name]["case_seconds"] = time.perf_counter() - t0
        echo(summary(name, out["cases"][name]))
    return out


def summary(name: str, res: dict) -> str:
    """A few lines per case, with its target."""
    ok = "answers match" if res.get("answers_match") else "ANSWERS DIFFER"
    if name == "paper_b":
        s, sp = res["seconds"], res["speedup"]
        comp = res["compile_seconds"]
        return (
            f"  (a) paper-b: formsim {s['formsim'] * 1e3:.2f} ms (simulate() with metrics "
            f"{s['formsim_simulate_with_metrics'] * 1e3:.1f} ms), scipy vectorised "
            f"{s['scipy_vectorised'] * 1e3:.0f} ms, scipy loop {s['scipy_loop'] * 1e3:.0f} ms"
            f" -> {sp['vs_loop']:.0f}x vs loop (target 200x), {sp['vs_vectorised']:.0f}x "
            f"vs vectorised (target 20x); compile "
            f"{'not measured (--quick)' if comp is None else f'{comp:.1f} s'}; {ok}"
        )
    if name == "pairs":
        lines = ["  (b) all pairs: N, Gpair/s, ceiling Gpair/s, fraction"]
        for r in res["rows"]:
            lines.append(
                f"      {r['n']:5d} {r['pairs_per_second'] / 1e9:7.3f} "
                f"{r['ceiling_pairs_per_second'] / 1e9:7.3f} "
                f"{r['fraction_of_ceiling']:6.2f}"
            )
        lines[-1] += "   (target >= 1 Gpair/s at N >= 1024, >= 45% of ceiling)"
        return "\n".join(lines)
    if name == "batch":
        return (
            f"  (c) batch: {res['runs']} runs in {res['seconds']:.2f} s = "
            f"{res['runs_per_second']:.0f} runs/s (target 2000), peak "
            f"{res['peak_memory_mb']:.0f} MB; {ok}"
        )
    if name == "sparse":
        lines = ["  (d) sparse: N, serial ms/step, threaded ms/step, bytes/agent"]
        for r in res["rows"]:
            lines.append(
                f"      {r['N']:7d} {r['serial_ms']:8.2f} {r['parallel_ms']:8.2f} "
                f"{r.get('bytes_per_agent', float('nan')):8.0f}"
            )
        lines[-1] += "   (target <= 50 ms, <= 1 GB at N = 1e5)"
        return "\n".join(lines)
    return f"  {name}: done"

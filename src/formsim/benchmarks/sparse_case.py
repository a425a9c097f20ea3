"""Benchmark (d): a sparse swarm of N = 100,000 with obstacles, one RK4 step at a time.

    python benchmarks/bench_sparse.py            # N = 1e3, 1e4, 1e5; many repeats
    python benchmarks/bench_sparse.py --quick    # the same sizes, few repeats (~20 s)
    python benchmarks/bench_sparse.py --sizes 1000,100000,300000 --json sparse.json

The case, for each N: a jittered square grid (spacing 1 m, jitter +-0.2 m) as the formation
template, the symmetric 6-nearest-neighbour graph of :meth:`SparseSwarm.from_template`
(``formation_pairs = "graph"``, about 6.4 edges per agent), and N/100 obstacles (r = 0.25 m,
R = 2 m) at random grid-cell centres over the whole area, so about 12 % of the agents are
inside some detection zone. Agents start at the template plus 5 cm noise with 0.1 m/s
random velocities; paper gains a = 2.5, beta = 15, gamma = 4; dt = 0.01 s.

Measured:

- ``compile``: first call of the serial and the threaded right-hand side and step, once in
  a fresh process with an empty numba cache (``NUMBA_CACHE_DIR`` set to a temporary
  folder: a real compile) and once in this process (normally a load from formsim's cache);
  numba's cache hits/misses say which;
- ``build``: :meth:`SparseSwarm.from_template` (k-d tree, CSR, cell list), wall time;
- ``step``: median wall time of one RK4 step (4 right-hand sides and the vector updates,
  into preallocated buffers) after two warm-up steps, serial and threaded (``prange`` on
  all numba threads);
- ``ns/(N k)``: step time divided by the number of edges ``nnz = N k``: flat if the step
  is O(N k);
- memory, three ways: ``static`` = bytes of the swarm's arrays (graph, obstacles, cell list)
  plus the state, the output and the stepper's five work vectors (``nbytes``);
  ``build peak`` = tracemalloc peak during construction (numpy and scipy allocations that
  go through Python's allocator hooks, i.e. all numpy arrays; not the k-d tree's C++ heap);
  ``step alloc`` = tracemalloc peak during one step (should be ~0: a step allocates
  nothing); and ``rss`` = the process's peak resident set (``ru_maxrss``), which includes
  the interpreter, numpy, scipy, numba and LLVM (about 200 MB before any swarm exists).

The answer is checked too: at N = 1e3 one sparse RK4 step equals one step of the dense
numpy reference (the terms of :mod:`formsim.protocols.paper` with ``w_ij = a_ij`` under
:class:`formsim.integrate.rk.RK4`) to 1e-10, and at every N the threaded step equals the
serial one bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numba
import numpy as np

from formsim.backends.sparse import SparseSwarm, Stepper

GAINS = {"a": 2.5, "beta": 15.0, "gamma": 4.0}
K = 6
DT = 0.01


def make_case(n: int, seed: int = 0):
    """Template points ``(n, 2)``, obstacle arrays and an initial state for ``n`` agents."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1)
    pts = grid.reshape(-1, 2)[:n].astype(float)
    pts += rng.uniform(-0.2, 0.2, pts.shape)
    m = max(1, n // 100)
    cells = rng.choice((side - 1) ** 2, m, replace=False)
    # Cell centres are >= 0.42 m from every jittered agent: no agent starts inside r.
    centers = np.stack([cells // (side - 1), cells % (side - 1)], -1) + 0.5
    obstacles = (centers, np.full(m, 0.25), np.full(m, 2.0))
    x0 = pts + 0.05 * rng.standard_normal(pts.shape)
    v0 = 0.1 * rng.standard_normal(pts.shape)
    return pts, obstacles, x0, v0


def _median_step(st: Stepper, y, out, reps: int) -> float:
    st.step(y, DT, out)
    st.step(y, DT, out)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        st.step(y, DT, out)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _cache_stats(st: Stepper) -> dict:
    s = st._f.stats
    return {"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values())}


def compile_times() -> dict:
    """First-call times of the kernels on a small case (compile or cache load)."""
    pts, obs, x0, v0 = make_case(400, seed=1)
    sw = SparseSwarm.from_template(pts, K, obstacles=obs, **GAINS)
    y = sw.pack(x0, v0)
    out = {}
    for name, par in (("serial", False), ("parallel", True)):
        st = Stepper(sw, parallel=par)
        t0 = time.perf_counter()
        st.rhs(y, np.empty_like(y))
        t_rhs = time.perf_counter() - t0
        t0 = time.perf_counter()
        st.step(y, DT)
        t_step = time.perf_counter() - t0
        out[name] = {"rhs_s": t_rhs, "step_rest_s": t_step, **_cache_stats(st)}
    t0 = time.perf_counter()
    Stepper(sw).check(y)
    out["check_s"] = time.perf_counter() - t0
    return out


def cold_compile_times() -> dict:
    """:func:`compile_times` in a fresh interpreter whose numba cache starts empty."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": tmp}
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, __file__, "--compile-only"],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        wall = time.perf_counter() - t0
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall
    return out


def dense_reference_error(n: int = 1000) -> float:
    """Max relative difference of one sparse RK4 step from the dense numpy reference."""
    from formsim.integrate.rk import RK4
    from formsim.model.obstacles import Obstacle, ObstacleField
    from formsim.model.potentials import get_kernel
    from formsim.protocols.paper import FormationTerm, ObstacleAvoidanceTerm, VelocityConsensusTerm

    pts, (c, r, big_r), x0, v0 = make_case(n, seed=2)
    sw = SparseSwarm.from_template(pts, K, obstacles=(c, r, big_r), **GAINS)
    adj = np.zeros((n, n))
    adj[np.repeat(np.arange(n), np.diff(sw.indptr)), sw.indices] = sw.weights
    h = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    field = ObstacleField([Obstacle(*o) for o in zip(c, r, big_r, strict=True)], 2)
    terms = (
        FormationTerm(GAINS["a"], get_kernel("log-inverse-square"), h, adj),
        VelocityConsensusTerm(GAINS["beta"], adj),
        ObstacleAvoidanceTerm(GAINS["gamma"], field),
    )

    def fun(t, y):
        x, v = y[: 2 * n].reshape(n, 2), y[2 * n :].reshape(n, 2)
        u = terms[0](x, v) + terms[1](x, v) + terms[2](x, v)
        return np.concatenate([v.ravel(), u.ravel()])

    y0 = sw.pack(x0, v0)
    ref = RK4(fun, 0.0, y0, DT, dt=DT)
    ref.step()
    got = Stepper(sw, parallel=False).step(y0, DT)
    return float(np.abs(got - ref.y).max() / np.abs(ref.y).max())


def bench_size(n: int, reps: int) -> dict:
    pts, obs, x0, v0 = make_case(n)
    tracemalloc.start()
    t0 = time.perf_counter()
    sw = SparseSwarm.from_template(pts, K, obstacles=obs, **GAINS)
    build = time.perf_counter() - t0
    build_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    y = sw.pack(x0, v0)
    row = {
        "N": n,
        "nnz": sw.nnz,
        "k_mean": sw.nnz / n,
        "obstacles": sw.n_obstacles,
        "cells": int(np.prod(sw.cell_shape)),
        "build_s": build,
        "build_peak_MB": build_peak / 1e6,
    }
    outs = {}
    for name, par in (("serial", False), ("parallel", True)):
        st = Stepper(sw, parallel=par)
        out = np.empty_like(y)
        row[f"{name}_ms"] = 1e3 * _median_step(st, y, out, reps)
        tracemalloc.start()
        st.step(y, DT, out)
        row[f"{name}_step_alloc_B"] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        outs[name] = out
        row["static_MB"] = (sw.nbytes + st.nbytes + y.nbytes + out.nbytes) / 1e6
    row["parallel_equals_serial"] = bool(np.array_equal(outs["serial"], outs["parallel"]))
    row["bytes_per_agent"] = row["static_MB"] * 1e6 / n
    best = min(row["serial_ms"], row["parallel_ms"])
    row["ns_per_Nk_serial"] = 1e6 * row["serial_ms"] / sw.nnz
    row["ns_per_Nk_best"] = 1e6 * best / sw.nnz
    row["rss_peak_MB"] = _rss_mb()
    return row


def run(quick: bool = False, sizes=(1_000, 10_000, 100_000)) -> dict:
    """Run the benchmark; returns a dict of machine info, compile times, rows and checks."""
    info = {
        "python": sys.version.split()[0],
        "numba": numba.__version__,
        "numpy": np.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "numba_threads": numba.get_num_threads(),
        "loadavg_at_start": os.getloadavg(),
        "rss_at_start_MB": _rss_mb(),
    }
    # A cold compile costs a fresh process and tens of seconds: not in --quick.
    comp = {"cold": None if quick else cold_compile_times(), "warm": compile_times()}
    info["threading_layer"] = numba.threading_layer()
    err = dense_reference_error(1000)
    rows = []
    for n in sizes:
        reps = (5 if quick else 20) if n >= 100_000 else (20 if quick else 100)
        rows.append(bench_size(int(n), reps))
    info["loadavg_at_end"] = os.getloadavg()
    target = next((r for r in rows if r["N"] == 100_000), None)
    meets = None
    if target is not None:
        meets = {
            "step_ms_best": min(target["serial_ms"], target["parallel_ms"]),
            "step_le_50ms": min(target["serial_ms"], target["parallel_ms"]) <= 50.0,
            "rss_le_1GB": target["rss_peak_MB"] <= 1024.0,
        }
    return {
        "info": info,
        "compile": comp,
        "rows": rows,
        "check": {"dense_step_rel_err_N1000": err, "ok": err <= 1e-10},
        "target_N1e5": meets,
    }


def _print(res: dict) -> None:
    info = res["info"]
    print(
        f"numba {info['numba']} ({info['threading_layer']}, {info['numba_threads']} threads), "
        f"{info['cores']} cores, load average at start {info['loadavg_at_start'][0]:.2f}, "
        f"at end {info['loadavg_at_end'][0]:.2f}"
    )
    for when, comp in res["compile"].items():
        for name in ("serial", "parallel"):
            c = comp[name]
            how = "compiled" if c["misses"] else "loaded from cache"
            print(
                f"first call ({when} cache), {name}: rhs {c['rhs_s']:.2f} s, "
                f"rest of step {c['step_rest_s']:.2f} s ({how})"
            )
    print(f"cold process (import + compile + small case): {comp_wall(res):.1f} s")
    cols = (  # (key, header, format)
        ("N", "N", "{:d}"),
        ("k_mean", "k", "{:.2f}"),
        ("obstacles", "m", "{:d}"),
        ("build_s", "build s", "{:.3f}"),
        ("serial_ms", "serial ms", "{:.3f}"),
        ("parallel_ms", "thread ms", "{:.3f}"),
        ("ns_per_Nk_serial", "ns/Nk ser", "{:.2f}"),
        ("ns_per_Nk_best", "ns/Nk best", "{:.2f}"),
        ("static_MB", "static MB", "{:.1f}"),
        ("bytes_per_agent", "B/agent", "{:.0f}"),
        ("build_peak_MB", "build MB", "{:.1f}"),
        ("serial_step_alloc_B", "step alloc B", "{:d}"),
        ("rss_peak_MB", "RSS MB", "{:.0f}"),
    )
    table = [[h for _, h, _ in cols]]
    table += [[fmt.format(r[k]) for k, _, fmt in cols] for r in res["rows"]]
    widths = [max(len(row[c]) for row in table) for c in range(len(cols))]
    for row in table:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)))
    same = all(r["parallel_equals_serial"] for r in res["rows"])
    chk = res["check"]
    print(
        f"check: sparse vs dense RK4 step at N=1000, max rel diff "
        f"{chk['dense_step_rel_err_N1000']:.1e} ({'ok' if chk['ok'] else 'FAIL'}); "
        f"threaded == serial bit for bit: {same}"
    )
    t = res["target_N1e5"]
    if t is not None:
        print(
            f"target at N=1e5: step {t['step_ms_best']:.1f} ms <= 50 ms: {t['step_le_50ms']}; "
            f"peak RSS <= 1 GB: {t['rss_le_1GB']}"
        )


def comp_wall(res: dict) -> float:
    return res["compile"]["cold"]["process_wall_s"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="few repeats")
    ap.add_argument("--sizes", default="1000,10000,100000", help="comma-separated N")
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument("--compile-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.compile_only:
        print(json.dumps(compile_times()))
        return
    sizes = tuple(int(float(s)) for s in args.sizes.split(","))
    res = run(quick=args.quick, sizes=sizes)
    _print(res)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2, default=float)


if __name__ == "__main__":
    main()

"""Sweep throughput and task overhead: one vs several local Dask workers.

    python benchmarks/bench_sweep.py            # 100,000 runs per configuration
    python benchmarks/bench_sweep.py --quick    # 6,000 runs (under a minute on 2 cores)
    python benchmarks/bench_sweep.py --runs 20000 --workers 0,1,2 --json bench.json

Each configuration runs the same sweep (paper-a over a cheap horizon, a 10-point grid
over ``protocol.a`` times ``runs / 10`` perturbed samples) through
:func:`formsim.sweep.run_sweep`, writing Parquet parts to a temporary directory, with
the default block size (estimated by timing one run) unless ``--block-size`` is given.

Measured (seconds):

- ``setup``: cluster start and worker warm-up (not counted in throughput);
- ``wall``: first task submitted to last part file written;
- ``compute``: the sum, over blocks, of the time each block spent inside its worker
  (initial states, ``simulate_batch`` calls, building the Arrow table);
- throughput ``runs / wall``; speedup relative to the 1-worker configuration;
- overhead ``1 - compute / (wall * workers)``: the share of worker time not spent in
  blocks (scheduling, serialisation, transfer, the driver writing parts, and idle workers
  at the tail of the sweep). ``per task`` is that lost time divided by the block count.

``workers = 0`` runs the blocks in this process, without Dask (a baseline of raw work).

Before the sweeps, a calibration runs the same kind of run in K plain processes at once
(no Dask, no files): ``ceiling`` is K times the 1-process time for M runs divided by the
wall time for K x M runs. It is what the machine itself allows; on a VM whose vCPUs
share a physical core it is well below K. ``efficiency`` is speedup / ceiling.
``ms/run`` is the in-worker compute time per run: if it grows with the worker count, the
CPUs (not Dask) limit the speedup. ``load`` is the 1-minute load average after the
configuration, to spot other processes competing for the CPUs.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import platform
import sys
import tempfile
import time

from formsim.sweep import run_sweep

SETS = {
    "time.t_final": 1.0,
    "time.dt": 0.05,
    "time.method": "dopri5",
    "time.rtol": 1e-3,
    "time.atol": 1e-3,
}
POINTS = 10


def _runs(n: int) -> float:
    from formsim import load_scenario, simulate

    sc = load_scenario("paper-a", SETS)
    simulate(sc)
    t0 = time.perf_counter()
    for _ in range(n):
        simulate(sc)
    return time.perf_counter() - t0


def ceiling(k: int, n: int) -> float:
    """Aggregate speedup of k plain processes over one, each doing n runs."""
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(k, mp_context=ctx) as ex:
        list(ex.map(_runs, [1] * k))  # imports, warm-up
        one = ex.submit(_runs, n).result()
        t0 = time.perf_counter()
        list(ex.map(_runs, [n] * k))
        wall = time.perf_counter() - t0
    return k * one / wall


def bench(runs: int, workers: int, block_size: int | None) -> dict:
    samples = max(1, runs // POINTS)
    with tempfile.TemporaryDirectory(prefix="formsim-bench-") as tmp:
        t0 = time.perf_counter()
        table, st = run_sweep(
            "paper-a",
            {"protocol.a": f"1:4:{POINTS}"},
            samples=samples,
            seed=0,
            sets=SETS,
            workers=workers,
            block_size=block_size,
            out=os.path.join(tmp, "s"),
            plots=False,
            return_stats=True,
        )
        total = time.perf_counter() - t0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    n = table.num_rows
    w = max(1, st.workers)
    lost = st.wall_s * w - st.compute_s
    return {
        "workers": workers,
        "runs": n,
        "block_size": st.block_size,
        "blocks": st.n_blocks,
        "run_time_estimate_s": st.run_time_estimate,
        "setup_s": st.setup_s,
        "wall_s": st.wall_s,
        "total_s": total,
        "compute_s": st.compute_s,
        "throughput_runs_per_s": n / st.wall_s,
        "overhead": lost / (st.wall_s * w),
        "overhead_per_task_ms": 1e3 * lost / st.n_blocks,
        "mean_block_s": st.compute_s / st.n_blocks,
        "compute_ms_per_run": 1e3 * st.compute_s / n,
        "loadavg_1min_after": load,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="6,000 runs per configuration")
    ap.add_argument(
        "--runs",
        type=int,
        default=None,
        help="runs per configuration (default 100,000; 6,000 with --quick)",
    )
    ap.add_argument(
        "--workers",
        default="1,2",
        help="comma-separated worker counts (0 = in-process, no Dask); default 1,2",
    )
    ap.add_argument("--block-size", type=int, default=None)
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    runs = args.runs or (6_000 if args.quick else 100_000)
    counts = [int(w) for w in args.workers.split(",")]
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(
        f"formsim sweep benchmark: {runs} runs of paper-a ({SETS}) per configuration; "
        f"{cpus} CPUs, Python {platform.python_version()}",
        flush=True,
    )
    calib = {k: ceiling(k, 150 if args.quick else 600) for k in sorted(set(counts) - {0})}
    print(
        "hardware ceiling (plain processes, no Dask): "
        + ", ".join(f"{k} -> {c:.2f}x" for k, c in calib.items()),
        flush=True,
    )
    rows = []
    for w in counts:
        rows.append(bench(runs, w, args.block_size))
        print(f"  workers={w}: {rows[-1]['wall_s']:.2f} s", file=sys.stderr, flush=True)
    base = next((r for r in rows if r["workers"] == 1), None)
    head = (
        f"{'workers':>7} {'runs':>7} {'blocks':>6} {'block':>6} {'setup s':>8} "
        f"{'wall s':>8} {'compute s':>9} {'runs/s':>8} {'speedup':>7} {'ceiling':>7} "
        f"{'effic.':>6} {'overhead':>8} {'ms/task':>8} {'ms/run':>7} {'load':>5}"
    )
    print(head)
    for r in rows:
        r["speedup_vs_1_worker"] = (
            r["throughput_runs_per_s"] / base["throughput_runs_per_s"] if base else None
        )
        r["ceiling"] = calib.get(r["workers"])
        sp = f"{r['speedup_vs_1_worker']:.2f}x" if base else "-"
        ce = f"{r['ceiling']:.2f}x" if r["ceiling"] else "-"
        ef = (
            f"{100 * r['speedup_vs_1_worker'] / r['ceiling']:.0f}%"
            if base and r["ceiling"]
            else "-"
        )
        print(
            f"{r['workers']:>7} {r['runs']:>7} {r['blocks']:>6} {r['block_size']:>6} "
            f"{r['setup_s']:>8.2f} {r['wall_s']:>8.2f} {r['compute_s']:>9.2f} "
            f"{r['throughput_runs_per_s']:>8.0f} {sp:>7} {ce:>7} {ef:>6} "
            f"{100 * r['overhead']:>7.1f}% {r['overhead_per_task_ms']:>8.1f} "
            f"{r['compute_ms_per_run']:>7.2f} {r['loadavg_1min_after']:>5.2f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"runs": runs, "cpus": cpus, "sets": SETS, "ceiling": calib, "results": rows},
                f,
                indent=2,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Every figure and table of docs/world.md (a changing world, docs/equations.md §11.5-11.7).

Made with formsim's command line, as a user would: ``formsim run`` on the three
built-ins of the changing world and on the variants the page discusses (a dwell time of
0.5 s for switching-union, a range of 3 m for proximity-flock, the CBF filter on
moving-crossing), ``formsim compare moving-crossing`` for the four protocols,
``formsim sweep proximity-flock`` over ``graph.range`` and ``formsim sweep switching-union``
over ``graph.period``. Each command's own outputs are read back (``summary.json``,
``compare.md``, ``summary.md`` and the sweeps' Parquet parts). Two facts come from the
Python API instead (``formsim.simulate``): the connected components of a proximity run's
final graph, and a chattering sweep sample rerun with a hysteresis band.

Usage (from the repository root)::

    python benchmarks/world_figures.py --out /tmp/world
    python benchmarks/world_figures.py --out /tmp/world --report-only   # reuse the runs

It copies the figures to ``docs/img/world-*.png`` (``--docs``), and writes the tables of
docs/world.md to ``<out>/tables.md`` (also printed), with each command's wall time.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: name -> (scenario, --set overrides): the runs of docs/world.md.
RUNS = {
    "switching": ("switching-union", ()),
    "switching-dwell-0.5": ("switching-union", ("graph.period=0.5",)),
    "proximity": ("proximity-flock", ()),
    "proximity-range-3": ("proximity-flock", ("graph.range=3",)),
    "moving-paper": ("moving-crossing", ()),
    "moving-cbf": ("moving-crossing", ("protocol.name=paper+cbf",)),
    "walls": ("docs/examples/walls.toml", ()),
}
#: docs/img/<name> <- <out>/<source>
FIGURES = {
    "world-switching.png": "runs/switching/world.png",
    "world-switching-velocities.png": "runs/switching/velocities.png",
    "world-switching-velocities-dwell-0.5.png": "runs/switching-dwell-0.5/velocities.png",
    "world-proximity.png": "runs/proximity-range-3/world.png",
    "world-proximity-paths.png": "runs/proximity-range-3/paths.png",
    "world-moving-obstacle.png": "runs/moving-cbf/paths.png",
    "world-moving-paper.png": "runs/moving-paper/paths.png",
    "world-compare-paths.png": "compare/compare_paths.png",
    "world-walls.png": "runs/walls/paths.png",
}
RANGES = (2.5, 3, 3.5, 4, 4.5)
#: dwell times of switching-union's periodic schedule (s)
PERIODS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.75, 1.0)


def _formsim(args: list[str]) -> float:
    """Run ``python -m formsim ARGS``; its wall time (s). Exit status 1 (a run that ended
    on an event, such as a collision) is a result, not a failure."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "formsim", *args], check=False)
    if done.returncode not in (0, 1):
        raise SystemExit(f"formsim {' '.join(args)}: exit status {done.returncode}")
    return time.perf_counter() - t0


def run_all(out: Path, samples: int, seed: int, workers: int) -> dict:
    """Every command of the page; returns their wall times (s)."""
    walls = {}
    for name, (scenario, sets) in RUNS.items():
        cmd = ["run", scenario, "--out", str(out / "runs" / name), "--force"]
        for s in sets:
            cmd += ["--set", s]
        walls[f"run {name}"] = _formsim(cmd)
    walls["compare"] = _formsim(
        ["compare", "moving-crossing", "--out", str(out / "compare"), "--force"]
    )
    sweep = out / "sweep"
    if sweep.exists():
        shutil.rmtree(sweep)  # a new sweep refuses a folder with a manifest
    grid = ",".join(f"{r:g}" for r in RANGES)
    cmd = ["sweep", "proximity-flock", "--grid", f"graph.range={grid}"]
    cmd += ["--samples", str(samples), "--seed", str(seed), "--workers", str(workers)]
    walls["sweep"] = _formsim([*cmd, "--out", str(sweep), "--no-plots", "-q"])
    dwell = out / "sweep-dwell"
    if dwell.exists():
        shutil.rmtree(dwell)
    grid = ",".join(f"{v:g}" for v in PERIODS)
    cmd = ["sweep", "switching-union", "--grid", f"graph.period={grid}", "--workers", "0"]
    walls["sweep dwell"] = _formsim([*cmd, "--out", str(dwell), "--no-plots", "-q"])
    return walls


def dwell_table(out: Path) -> str:
    """The dwell-time sweep of switching-union (one run per point, the scenario's start):
    its summary.md table with the final errors and claims C1, C2 from the Parquet parts."""
    import pyarrow.parquet as pq

    cols = ["graph.period", "status", "formation_error", "velocity_disagreement", "C1", "C2"]
    tab = pq.read_table(out / "sweep-dwell" / "parts", columns=cols).to_pylist()
    lines = [
        "| graph.period (s) | status | final formation error (m) "
        "| final velocity disagreement (m/s) | C1 | C2 |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(tab, key=lambda r: r["graph.period"]):
        lines.append(
            f"| {r['graph.period']:g} | {r['status']} | {r['formation_error']:.3g} "
            f"| {r['velocity_disagreement']:.3g} | {'yes' if r['C1'] else 'no'} "
            f"| {'yes' if r['C2'] else 'no'} |"
        )
    return "\n".join(lines)


def _final_spread(x_final, n: int, d: int) -> float:
    """The largest distance between two agents at the end (m)."""
    x = np.asarray(x_final, dtype=float).reshape(n, d)
    return float(np.linalg.norm(x[:, None] - x[None], axis=-1).max())


def runs_table(out: Path) -> str:
    """One row per run: status, final errors, clearance, what the graph did."""
    head = (
        "| run | command | status | formation error (m) | velocity disagreement (m/s) "
        "| min clearance (m) | final spread (m) | graph changes | link on / off "
        "| spanning tree (% of time) | joint windows (longest, s) | final graph |"
    )
    lines = [head, "|" + "---|" * 12]
    for name, (scenario, sets) in RUNS.items():
        s = json.loads((out / "runs" / name / "summary.json").read_text("utf-8"))
        m, w = s["metrics"], s.get("world")
        cmd = f"`formsim run {scenario}" + "".join(f" --set {x}" for x in sets) + "`"
        clear = m["min_obstacle_clearance"]
        clear_txt = f"{min(clear):.3g}" if clear else "-"
        spread = _final_spread(s["final"]["x"], s["n_agents"], s["dim"])
        status = s["status"]
        if s["event"] is not None:
            status += f" at t = {s['event']['t']:.3g} s"
        if w is None:
            graph = ["-"] * 5
        else:
            tree = w["spanning_tree"]["fraction"]
            jw = w["joint"]
            longest = "-" if jw["max_length"] is None else f"{jw['max_length']:.3g}"
            tail = " (tail not jointly connected)" if jw["tail_disconnected"] else ""
            graph = [
                str(w["changes"]),
                f"{w['proximity']['on']} / {w['proximity']['off']}",
                "-" if tree is None else f"{100 * tree:.3g}",
                f"{jw['count']} ({longest}){tail}",
                f"{w['links']['final']} links",
            ]
        cells = [
            name,
            cmd,
            status,
            f"{m['formation_error']:.3g}",
            f"{m['velocity_disagreement']:.3g}",
            clear_txt,
            f"{spread:.3g}",
            *graph,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def compare_table(out: Path) -> str:
    """The table of ``formsim compare``'s compare.md, as it wrote it."""
    text = (out / "compare" / "compare.md").read_text("utf-8")
    return "\n".join(ln for ln in text.splitlines() if ln.startswith("|"))


def sweep_table(out: Path) -> str:
    """The sweep's summary.md table, with columns from its Parquet parts: how many runs hold
    claim C2 (velocity consensus), the median final velocity disagreement, the median
    largest final distance between two agents, how many runs end split (that distance
    > 50 m: the two halves drift apart at about 3 m/s), and how many end on a full graph
    log (links chattering at the range, docs/equations.md §11.6)."""
    import pyarrow.parquet as pq

    summary = (out / "sweep" / "summary.md").read_text("utf-8")
    rows = [ln for ln in summary.splitlines() if ln.startswith("|")]
    cols = ["point", "x_final", "C2", "velocity_disagreement", "message"]
    tab = pq.read_table(out / "sweep" / "parts", columns=cols).to_pydict()
    manifest = json.loads((out / "sweep" / "manifest.json").read_text("utf-8"))
    point = np.asarray(tab["point"])
    d = 2  # proximity-flock is planar
    spread = np.array([_final_spread(x, len(x) // d, d) for x in tab["x_final"]])
    c2 = np.asarray(tab["C2"], dtype=bool)
    vd = np.asarray(tab["velocity_disagreement"], dtype=float)
    chatter = np.array(["the graph changed more than" in m for m in tab["message"]])
    extra = [
        "C2 holds",
        "median final velocity disagreement (m/s)",
        "median final spread (m)",
        "split (> 50 m)",
        "graph log full",
    ]
    out_rows = [rows[0].rstrip() + " " + " | ".join(extra) + " |"]
    out_rows.append(rows[1].rstrip() + "---|" * len(extra))
    for k, ln in enumerate(rows[2:]):
        at = point == k
        cells = [
            f"{int(c2[at].sum())} / {int(at.sum())}",
            f"{np.median(vd[at]):.3g}",
            f"{np.median(spread[at]):.3g}",
            str(int((spread[at] > 50.0).sum())),
            str(int(chatter[at].sum())),
        ]
        out_rows.append(ln.rstrip() + " " + " | ".join(cells) + " |")
    note = (
        f"{manifest['samples']} samples per point, seed {manifest['seed']}, init {manifest['init']}"
    )
    return note + "\n\n" + "\n".join(out_rows)


def _components(adjacency) -> int:
    """Connected components of an undirected graph ``(n, n)``."""
    from scipy.sparse.csgraph import connected_components

    return int(connected_components(np.asarray(adjacency) > 0, directed=False)[0])


def proximity_table(out: Path) -> str:
    """Through the Python API: the components of each proximity run's final graph, and the
    hysteresis cure for a chattering sweep sample (the first at range 3 whose graph log
    filled up, rerun with ``graph.hysteresis`` = 0, 0.01, 0.1 m)."""
    from formsim.sweep import initial_state

    import formsim

    lines = ["| run | final graph: links (directed) | components |", "|---|---|---|"]
    for name, (scenario, sets) in RUNS.items():
        if scenario != "proximity-flock":
            continue
        over = {k: float(v) for k, v in (x.split("=") for x in sets)}
        r = formsim.simulate(formsim.load_scenario(scenario, overrides=over))
        final = r.world_log.at(float(r.t[-1]))
        lines.append(f"| {name} | {int((final > 0).sum())} | {_components(final)} |")

    import pyarrow.parquet as pq

    manifest = json.loads((out / "sweep" / "manifest.json").read_text("utf-8"))
    seed, init = manifest["seed"], manifest["init"]
    tab = pq.read_table(out / "sweep" / "parts", columns=["point", "sample", "message"])
    rows = tab.to_pylist()
    k = RANGES.index(3)
    full = [r for r in rows if r["point"] == k and "the graph changed more than" in r["message"]]
    if not full:
        return "\n".join(lines)
    sample = full[0]["sample"]
    lines += [
        "",
        f"Sweep sample {sample} at graph.range = 3 (seed {seed}), rerun with a hysteresis band:",
        "",
        "| graph.hysteresis (m) | status | reached t (s) | link changes (on / off) "
        "| busiest pair: changes, from t (s), median gap (s) |",
        "|---|---|---|---|---|",
    ]
    for hyst in (0.0, 0.01, 0.1):
        sc = formsim.load_scenario(
            "proximity-flock", overrides={"graph.range": 3.0, "graph.hysteresis": hyst}
        )
        x0, v0 = initial_state(sc, init, seed, k, sample)
        r = formsim.simulate(sc.with_state(x0, v0))
        ev = r.world_log.events
        pairs, counts = np.unique(ev[:, 1:3].astype(int), axis=0, return_counts=True)
        top = pairs[counts.argmax()]
        tt = ev[(ev[:, 1] == top[0]) & (ev[:, 2] == top[1]), 0]
        gap = f"{np.median(np.diff(tt)):.2g}" if tt.size > 1 else "-"
        prox = r.world["proximity"]
        lines.append(
            f"| {hyst:g} | {r.status} | {float(r.t[-1]):.4g} | {prox['events']} "
            f"({prox['on']} / {prox['off']}) | ({top[0]}, {top[1]}): {tt.size}, "
            f"{tt[0]:.3g}, {gap} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/formsim-world"))
    ap.add_argument("--docs", type=Path, default=Path("docs"))
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--seed", type=int, default=15)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--report-only", action="store_true", help="reuse the runs in --out")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    walls_file = args.out / "walls.json"
    if not args.report_only:
        walls = run_all(args.out, args.samples, args.seed, args.workers)
        walls_file.write_text(json.dumps(walls, indent=1))
    walls = json.loads(walls_file.read_text()) if walls_file.exists() else {}
    (args.docs / "img").mkdir(parents=True, exist_ok=True)
    for dst, src in FIGURES.items():
        shutil.copyfile(args.out / src, args.docs / "img" / dst)
    parts = [
        "## Runs\n",
        runs_table(args.out),
        "\n## formsim compare moving-crossing\n",
        compare_table(args.out),
        "\n## formsim sweep proximity-flock --grid graph.range=...\n",
        sweep_table(args.out),
        "\n## formsim sweep switching-union --grid graph.period=...\n",
        dwell_table(args.out),
        "\n## Proximity graphs through the API\n",
        proximity_table(args.out),
        "\n## Wall times (s)\n",
        "\n".join(f"- {k}: {v:.0f}" for k, v in walls.items()),
    ]
    text = "\n".join(parts) + "\n"
    (args.out / "tables.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

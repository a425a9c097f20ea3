"""The robustness study of docs/robustness.md, made with ``formsim sweep``.

How much delay, packet loss and position noise (docs/equations.md §11) each protocol
survives: for every scenario, protocol and network axis, one ``formsim sweep`` over the
axis with ``--samples N`` seeded starts per point (the sweep's own initial-state
distribution, ``perturb:0.5:0.1``, and per sample its own network draws, the same at every
grid point). Success: the run ends ``ok`` (no collision, no divergence) with the final
formation error within the scenario's ``formation_tolerance``. Rates carry Wilson 95%
intervals (``scipy.stats.binomtest``).

Usage (from the repository root; the Parquet results go to ``--out``)::

    python benchmarks/robustness.py --samples 200 --out /tmp/robustness
    python benchmarks/robustness.py --report-only --out /tmp/robustness

It writes ``docs/robustness.md``'s tables and ``docs/img/robustness_<scenario>.png``
(``--docs``), and ``docs/robustness.json`` with every count.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCENARIOS = ("octahedron-3d", "saturated-crossing")
PROTOCOLS = ("paper", "linear-consensus", "olfati-saber", "paper+cbf")
#: axis -> (scenario key, values, fixed settings). Loss and noise need sampled links: a
#: period of 0.05 s, without delay. The noise axis's 0 is the loss axis's 0 (same runs).
AXES = {
    "delay": ("network.delay", (0.0, 0.05, 0.1, 0.2, 0.5, 1.0), ()),
    "loss": ("network.loss", (0.0, 0.1, 0.3, 0.5), ("network.period=0.05",)),
    "noise": ("network.noise_position", (0.05, 0.1, 0.2), ("network.period=0.05",)),
}
UNITS = {"delay": "τ (s)", "loss": "p", "noise": "σ_x (m)"}


def _dir(out: Path, scenario: str, protocol: str, axis: str) -> Path:
    return out / scenario / protocol.replace("+", "_") / axis


def run_sweeps(out: Path, samples: int, seed: int, workers: int, scenarios, protocols) -> dict:
    """One ``formsim sweep`` per scenario, protocol and axis; returns their wall times."""
    walls = {}
    for scenario in scenarios:
        for protocol in protocols:
            for axis, (key, values, fixed) in AXES.items():
                where = _dir(out, scenario, protocol, axis)
                cmd = [sys.executable, "-m", "formsim", "sweep", scenario]
                cmd += ["--grid", f"{key}={','.join(map(str, values))}"]
                cmd += ["--set", f"protocol.name={protocol}"]
                for item in fixed:
                    cmd += ["--set", item]
                cmd += ["--samples", str(samples), "--seed", str(seed)]
                cmd += ["--workers", str(workers), "--out", str(where), "--no-plots", "-q"]
                if (where / "manifest.json").exists():
                    cmd.append("--resume")
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True)
                walls[f"{scenario}/{protocol}/{axis}"] = time.perf_counter() - t0
                print(
                    f"{scenario} {protocol} {axis}: {walls[f'{scenario}/{protocol}/{axis}']:.0f} s"
                )
    return walls


def wilson(k: int, n: int) -> tuple[float, float]:
    """The Wilson 95% interval of a success rate ``k / n``."""
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def collect(out: Path, scenarios, protocols) -> dict:
    """Per scenario, axis, protocol and value: runs, successes, collisions, rate, interval."""
    import formsim
    from formsim.studies.sweep import load_results

    data: dict = {}
    for scenario in scenarios:
        tol = formsim.load_scenario(scenario).formation_tolerance
        for axis, (key, values, _) in AXES.items():
            for protocol in protocols:
                where = _dir(out, scenario, protocol, axis)
                if not where.exists():
                    continue
                table = load_results(where)
                col = table[key].to_numpy()
                status = np.asarray(table["status"].to_pylist(), dtype=object)
                fe = np.array(
                    [np.nan if f is None else f for f in table["formation_error"].to_pylist()]
                )
                ok = (status == "ok") & (fe <= tol)
                rows = []
                if axis == "noise":  # σ = 0: the loss axis's p = 0 runs
                    rows += collect_zero(data, scenario, protocol)
                for value in values:
                    sel = np.isclose(col, value)
                    n, k = int(sel.sum()), int(ok[sel].sum())
                    safe = int((status[sel] == "ok").sum())
                    lo, hi = wilson(k, n)
                    finite = fe[sel][np.isfinite(fe[sel])]
                    rows.append(
                        {
                            "value": float(value),
                            "runs": n,
                            "success": k,
                            "collision": int((status[sel] == "collision").sum()),
                            "diverged": int((status[sel] == "diverged").sum()),
                            "rate": k / n,
                            "wilson95": [lo, hi],
                            "safe": safe,
                            "safe_rate": safe / n,
                            "safe_wilson95": list(wilson(safe, n)),
                            "formation_error_median": float(np.median(finite))
                            if finite.size
                            else None,
                        }
                    )
                data.setdefault(scenario, {}).setdefault(axis, {})[protocol] = rows
    return data


def collect_zero(data: dict, scenario: str, protocol: str) -> list:
    rows = data.get(scenario, {}).get("loss", {}).get(protocol, [])
    return [dict(rows[0], value=0.0)] if rows and rows[0]["value"] == 0.0 else []


def half_delay(rows: list) -> str:
    """Where the success rate first falls below 50% along the delay axis, in words."""
    prev = None
    for r in rows:
        if r["rate"] < 0.5:
            if prev is None:
                return f"below 50% already at τ = {r['value']:g} s"
            last = f"τ = {prev['value']:g} s ({prev['rate']:.0%})"
            return f"between {last} and {r['value']:g} s ({r['rate']:.0%})"
        prev = r
    return f"not below 50% up to τ = {rows[-1]['value']:g} s" if rows else "not measured"


def figure(data: dict, scenario: str, path: Path) -> None:
    """Heatmaps, protocols by axis value, one column per axis: the success rate (top) and
    the rate of runs without collision or divergence (bottom), with Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_data = data[scenario]
    widths = [len(next(iter(by.values()))) for by in axes_data.values()]
    fig, axs = plt.subplots(
        2,
        len(widths),
        figsize=(1.15 * sum(widths) + 2.5, 6.6),
        squeeze=False,
        gridspec_kw={"width_ratios": widths},
        layout="constrained",
    )
    measures = (("rate", "wilson95", "success"), ("safe_rate", "safe_wilson95", "no collision"))
    for row, (rate, ci, label) in enumerate(measures):
        for col, (axis, by_proto) in enumerate(axes_data.items()):
            im = _panel(axs[row, col], axis, by_proto, rate, ci, label, col == 0)
    fig.colorbar(im, ax=axs.ravel().tolist(), label="rate", shrink=0.8)
    fig.suptitle(
        f"{scenario}: rates over the seeded starts of each cell, Wilson 95% intervals",
        fontsize=10,
    )
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _panel(ax, axis: str, by_proto: dict, rate: str, ci: str, label: str, names: bool):
    protos = [p for p in PROTOCOLS if p in by_proto]
    values = [r["value"] for r in by_proto[protos[0]]]
    grid = np.array([[r[rate] for r in by_proto[p]] for p in protos])
    im = ax.imshow(grid, vmin=0, vmax=1, cmap="cividis", aspect="auto")
    for i, p in enumerate(protos):
        for j, r in enumerate(by_proto[p]):
            lo, hi = r[ci]
            color = "black" if r[rate] > 0.55 else "white"
            text = f"{r[rate]:.0%}\n{100 * lo:.0f}-{100 * hi:.0f}"
            ax.text(j, i, text, ha="center", va="center", fontsize=7, color=color)
    ax.set_xticks(range(len(values)), [f"{v:g}" for v in values])
    ax.set_yticks(range(len(protos)), protos if names else [])
    ax.set_xlabel(UNITS[axis])
    kind = "continuous links" if axis == "delay" else "sampled, T_s = 0.05 s"
    ax.set_title(f"{label}: {axis}\n({kind})", fontsize=9)
    return im


def markdown(data: dict, samples: int, walls: dict) -> str:
    """The tables of docs/robustness.md: per scenario and axis, the success rate with its
    Wilson interval, then the rate without collision or divergence and the median final
    formation error; the delay at which success falls below 50%."""
    lines = []
    for scenario, axes_data in data.items():
        lines.append(f"### {scenario}\n")
        lines.append(f"![success heatmaps](img/robustness_{scenario}.png)\n")
        for axis, by_proto in axes_data.items():
            protos = [p for p in PROTOCOLS if p in by_proto]
            values = [r["value"] for r in by_proto[protos[0]]]
            head = "| protocol | " + " | ".join(f"{v:g}" for v in values) + " |"
            rule = "|---|" + "---|" * len(values)
            lines += [f"{axis}, {UNITS[axis]}: success, Wilson 95% interval\n", head, rule]
            for p in protos:
                cells = []
                for r in by_proto[p]:
                    lo, hi = r["wilson95"]
                    cells.append(f"{r['rate']:.0%} [{lo:.0%}, {hi:.0%}]")
                lines.append(f"| {p} | " + " | ".join(cells) + " |")
            lines += [
                "",
                f"{axis}: no collision or divergence / median final formation error (m)\n",
            ]
            lines += [head, rule]
            for p in protos:
                cells = []
                for r in by_proto[p]:
                    fe = r["formation_error_median"]
                    cells.append(f"{r['safe_rate']:.0%} / {'-' if fe is None else f'{fe:.2g}'}")
                lines.append(f"| {p} | " + " | ".join(cells) + " |")
            lines.append("")
        lines.append("Delay at which success falls below 50%:\n")
        for p, rows in axes_data.get("delay", {}).items():
            lines.append(f"- {p}: {half_delay(rows)}")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("/tmp/formsim-robustness"))
    ap.add_argument("--docs", type=Path, default=Path("docs"))
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--protocols", default=",".join(PROTOCOLS))
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    scenarios = args.scenarios.split(",")
    protocols = args.protocols.split(",")
    walls = {}
    if not args.report_only:
        walls = run_sweeps(args.out, args.samples, args.seed, args.workers, scenarios, protocols)
        (args.out / "walls.json").write_text(json.dumps(walls, indent=1))
    elif (args.out / "walls.json").exists():
        walls = json.loads((args.out / "walls.json").read_text())
    data = collect(args.out, scenarios, protocols)
    (args.docs / "img").mkdir(parents=True, exist_ok=True)
    for scenario in data:
        figure(data, scenario, args.docs / "img" / f"robustness_{scenario}.png")
    record = {"samples": args.samples, "seed": args.seed, "wall_seconds": walls, "results": data}
    (args.docs / "robustness.json").write_text(json.dumps(record, indent=1))
    (args.out / "tables.md").write_text(markdown(data, args.samples, walls))
    print(markdown(data, args.samples, walls))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

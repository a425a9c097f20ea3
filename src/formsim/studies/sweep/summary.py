"""Summaries of a sweep: per-point success rates and convergence times, as tables and heatmaps.

:func:`summarize` reduces the run table to one row per grid point; :func:`write_summary`
writes it as ``summary.csv`` and ``summary.md`` and, for a 2-D grid, as heatmaps of the
success rate and the median convergence time.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...metrics import METRICS
from ...outputs.atomic import atomic_write
from .plan import SweepPlan

__all__ = ["summarize", "write_summary"]

_COUNTS = ("runs", "ok", "collision", "diverged", "success")
_CONV_UNIT = METRICS["convergence_time"].unit


def summarize(table, grid_keys: Sequence[str]):
    """Per grid point: runs, ok/collision/diverged counts, successes, success rate, and the
    median and 90th percentile (linear interpolation) of convergence time over the
    successful runs (null if none). Success: status ``ok`` and converged by ``t_final``."""
    import pyarrow as pa

    point = table["point"].to_numpy()
    if point.size == 0:
        return pa.table({"point": pa.array([], pa.int64())})
    order = np.argsort(point, kind="stable")
    point = point[order]
    status = np.asarray(table["status"].to_pylist(), dtype=object)[order]
    success = table["success"].to_numpy(zero_copy_only=False)[order]
    conv = table["convergence_time"].to_numpy(zero_copy_only=False).astype(float)[order]
    keys, starts = np.unique(point, return_index=True)
    ends = np.append(starts[1:], point.size)
    cols: dict[str, list] = {
        k: [] for k in (*_COUNTS, "success_rate", "convergence_median", "convergence_p90")
    }
    for s, e in zip(starts, ends, strict=True):
        st, ok = status[s:e], success[s:e]
        c = conv[s:e][ok]
        cols["runs"].append(e - s)
        cols["ok"].append(int((st == "ok").sum()))
        cols["collision"].append(int((st == "collision").sum()))
        cols["diverged"].append(int((st == "diverged").sum()))
        cols["success"].append(int(ok.sum()))
        cols["success_rate"].append(float(ok.mean()))
        cols["convergence_median"].append(float(np.median(c)) if c.size else None)
        cols["convergence_p90"].append(float(np.percentile(c, 90)) if c.size else None)
    first = order[starts]
    out = {"point": pa.array(keys, pa.int64())}
    for k in grid_keys:
        out[k] = table[k].take(pa.array(first))
    for k, v in cols.items():
        out[k] = pa.array(v, pa.int64() if k in _COUNTS else pa.float64())
    return pa.table(out)


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_summary(
    table, plan: SweepPlan, out, manifest: dict | None = None, *, plots: bool = True
) -> list[Path]:
    """Write ``summary.csv``, ``summary.md`` and, for 2-D grids, heatmap PNGs into ``out``."""
    import pyarrow.csv as pcsv

    out = Path(out)
    summ = summarize(table, plan.grid_keys)
    written = [out / "summary.csv", out / "summary.md"]
    atomic_write(out / "summary.csv", lambda f: pcsv.write_csv(summ, f))
    images = []
    if plots and len(plan.axes) == 2 and summ.num_rows == plan.n_points:
        images = _heatmaps(summ, plan, out)
        written += images
    man = manifest or {}
    n_ok = int(np.sum(table["success"].to_numpy(zero_copy_only=False)))
    lines = [
        f"# Sweep: {plan.source}",
        "",
        f"- scenario sha256 `{plan.scenario_sha256()[:16]}`, formsim "
        f"{man.get('formsim_version', '?')}",
    ]
    for a in plan.axes:
        lines.append(
            f"- grid `{a.key}` = `{a.spec or ','.join(map(str, a.values))}` "
            f"({len(a.values)} values)"
        )
    if plan.samples:
        lines.append(
            f"- {plan.samples} samples per point, init `{plan.init.text()}`, seed {plan.seed}"
        )
    else:
        lines.append("- one run per point from the scenario's initial state")
    lines.append(
        f"- {plan.n_runs} runs over {plan.n_points} points in "
        f"{man.get('n_blocks', '?')} blocks of {man.get('block_size', '?')}"
    )
    rate = n_ok / max(1, table.num_rows)
    lines += [
        f"- success (status ok and converged by t_final): {n_ok}/{table.num_rows} "
        f"({100 * rate:.1f} %)",
        "",
    ]
    head = [
        "point",
        *plan.grid_keys,
        "runs",
        "success rate",
        f"median conv. time ({_CONV_UNIT})",
        f"p90 conv. time ({_CONV_UNIT})",
        "collisions",
        "diverged",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = summ.to_pylist()
    limit = 1000
    for r in rows[:limit]:
        cells = [
            r["point"],
            *(r[k] for k in plan.grid_keys),
            r["runs"],
            f"{100 * r['success_rate']:.1f} %",
            r["convergence_median"],
            r["convergence_p90"],
            r["collision"],
            r["diverged"],
        ]
        lines.append("| " + " | ".join(_fmt(c) for c in cells) + " |")
    if len(rows) > limit:
        lines.append(f"\n({len(rows) - limit} more points in summary.csv)")
    for img in images:
        lines += ["", f"![{img.stem}]({img.name})"]
    text = "\n".join(lines) + "\n"
    atomic_write(out / "summary.md", text.encode())
    return written


def _heatmaps(summ, plan: SweepPlan, out: Path) -> list[Path]:
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    a0, a1 = plan.axes
    shape = (len(a0.values), len(a1.values))
    paths = []
    for col, title, fname in (
        ("success_rate", "success rate", "heatmap_success_rate.png"),
        (
            "convergence_median",
            f"median {METRICS['convergence_time'].label} ({_CONV_UNIT})",
            "heatmap_convergence_median.png",
        ),
    ):
        vals = np.array(
            [np.nan if v is None else v for v in summ[col].to_pylist()], dtype=float
        ).reshape(shape)
        fig = Figure(figsize=(1.2 + 0.55 * shape[1] + 2.0, 1.2 + 0.45 * shape[0] + 0.8))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        masked = np.ma.masked_invalid(vals)
        kw = {"vmin": 0.0, "vmax": 1.0} if col == "success_rate" else {}
        cmap = colormaps["viridis"].with_extremes(bad="#cccccc")
        im = ax.imshow(masked, origin="lower", aspect="auto", cmap=cmap, **kw)
        ax.set_xticks(
            range(shape[1]), [f"{v:.3g}" for v in a1.values], rotation=45 if shape[1] > 6 else 0
        )
        ax.set_yticks(range(shape[0]), [f"{v:.3g}" for v in a0.values])
        ax.set_xlabel(a1.key)
        ax.set_ylabel(a0.key)
        ax.set_title(title)
        if vals.size <= 400:
            for i in range(shape[0]):
                for j in range(shape[1]):
                    if np.isfinite(vals[i, j]):
                        ax.text(
                            j,
                            i,
                            f"{vals[i, j]:.2g}",
                            ha="center",
                            va="center",
                            fontsize=7,
                            color="w" if im.norm(vals[i, j]) < 0.5 else "k",
                        )
        fig.colorbar(im, ax=ax)
        fig.tight_layout()
        path = out / fname
        atomic_write(path, lambda f, fig=fig: fig.savefig(f, format="png", dpi=110))
        paths.append(path)
    return paths

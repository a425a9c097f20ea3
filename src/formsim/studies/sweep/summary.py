"""Summaries of a sweep: per-point outcomes and statistics with their intervals, paired
differences between points, as tables and figures.

:func:`summarize` reduces the run table to one row per grid point (outcome counts,
success and trapped rates with Wilson intervals, the Kaplan-Meier median convergence
time, medians of the final formation error, control effort and peak ‖u‖ with exact
intervals, and the means of the costs); :func:`paired_differences` compares every point
with a baseline sample by sample (McNemar for success, paired differences for the
metrics), for paired sweeps (common random numbers). :func:`write_summary` writes
``summary.csv``, ``summary.md``, ``paired.csv``, ``km.png``, for a 2-D grid the heatmaps,
and with ``latex`` ``summary.tex`` and ``paired.tex``. The statistics are those of
:mod:`formsim.studies.stats` (read its docstring for their definitions).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...metrics import METRICS
from ...outcome import OUTCOMES
from ...outputs.atomic import atomic_write
from ..stats import LEVEL, Interval, convergence_km, mcnemar, median_ci, paired_difference, wilson
from .plan import SweepPlan

__all__ = ["summarize", "paired_differences", "write_summary", "PAIRED_METRICS", "MAX_KM_CURVES"]

_CONV_UNIT = METRICS["convergence_time"].unit
#: Outcome counts of the summary, as columns (``not formed`` -> ``not_formed``).
_OUTCOME_COLUMNS = {o: o.replace(" ", "_") for o in ("formed", "not formed", "trapped", *OUTCOMES)}
#: Metrics whose paired differences :func:`paired_differences` reports.
#: ``convergence_time`` is imputed: a run that never converged counts at its horizon.
PAIRED_METRICS = ("convergence_time", "formation_error", "control_effort", "max_control")
#: Most curves in ``km.png``; a larger grid shows this many points, evenly spread.
MAX_KM_CURVES = 12


def _groups(table):
    """``(point ids, [row indices of each point, in table order]))``."""
    point = np.asarray(table["point"].to_numpy(), dtype=np.int64)
    order = np.argsort(point, kind="stable")
    keys, starts = np.unique(point[order], return_index=True)
    ends = np.append(starts[1:], point.size)
    return keys, [order[s:e] for s, e in zip(starts, ends, strict=True)]


def _float(table, name: str) -> np.ndarray:
    """A float column with nulls as NaN."""
    return np.array([np.nan if v is None else v for v in table[name].to_pylist()], dtype=float)


def _finite_mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def _km(conv: np.ndarray, horizon: np.ndarray, level: float):
    return convergence_km(conv, horizon, level)


def summarize(table, grid_keys: Sequence[str], level: float = LEVEL):
    """One row per grid point (a :class:`pyarrow.Table`).

    Columns: ``point``, the grid keys, ``runs``, the outcome counts ``formed``,
    ``not_formed``, ``trapped``, ``collision``, ``diverged``; ``success`` (formed runs)
    and ``success_rate`` with its Wilson interval ``success_low``, ``success_high``;
    ``trapped_rate`` (outcome ``trapped``) with ``trapped_low``, ``trapped_high``;
    ``convergence_km_median`` with ``_low``, ``_high``: the Kaplan-Meier median of
    convergence time over all runs (a run that did not converge is censored at its
    horizon; null where half the runs or more never converged); and for
    ``formation_error``, ``control_effort`` and ``max_control`` the ``_median`` with its
    exact interval ``_median_low``, ``_median_high`` (the costs also their ``_mean``).
    Intervals are two-sided at ``level``; undefined values are null.
    """
    import pyarrow as pa

    if table.num_rows == 0:
        return pa.table({"point": pa.array([], pa.int64())})
    keys, groups = _groups(table)
    outcome = np.asarray(table["outcome"].to_pylist(), dtype=object)
    conv, horizon = _float(table, "convergence_time"), _float(table, "horizon")
    values = {k: _float(table, k) for k in ("formation_error", "control_effort", "max_control")}
    counts = ["runs", *_OUTCOME_COLUMNS.values(), "success"]
    cols: dict[str, list] = {c: [] for c in counts}

    def put(name: str, iv: Interval, suffix=("", "_low", "_high")) -> None:
        for s, v in zip(suffix, (iv.estimate, iv.low, iv.high), strict=True):
            cols.setdefault(name + s, []).append(v)

    for rows in groups:
        oc = outcome[rows]
        n = len(rows)
        cols["runs"].append(n)
        for o, c in _OUTCOME_COLUMNS.items():
            cols[c].append(int((oc == o).sum()))
        k = int((oc == "formed").sum())
        cols["success"].append(k)
        put("success", wilson(k, n, level), ("_rate", "_low", "_high"))
        put("trapped", wilson(int((oc == "trapped").sum()), n, level), ("_rate", "_low", "_high"))
        put("convergence_km", _km(conv[rows], horizon[rows], level).median, _MEDIAN)
        for name, v in values.items():
            if name != "formation_error":
                cols.setdefault(f"{name}_mean", []).append(_finite_mean(v[rows]))
            put(f"{name}_median", median_ci(v[rows], level))
    first = [int(rows[0]) for rows in groups]
    out = {"point": pa.array(keys, pa.int64())}
    for k in grid_keys:
        out[k] = table[k].take(pa.array(first))
    for k, v in cols.items():
        out[k] = pa.array(v, pa.int64() if k in counts else pa.float64())
    return pa.table(out)


_MEDIAN = ("_median", "_low", "_high")


def paired_differences(table, grid_keys: Sequence[str], baseline: int = 0, level: float = LEVEL):
    """Every point against ``baseline``, sample by sample (a :class:`pyarrow.Table`).

    Meaningful for a paired sweep (common random numbers), where sample ``s`` starts from
    the same state at every point. Columns: ``point``, the grid keys, ``baseline``,
    ``pairs`` (samples run at both), ``starts_differ`` (pairs whose ``x0``/``v0`` differ,
    e.g. a shared draw that fell inside an obstacle at one point and was redrawn);
    McNemar's exact test of success (outcome ``formed``): ``both``, ``only_point``,
    ``only_baseline``, ``neither``, ``mcnemar_p`` and ``success_diff`` (point's rate minus
    the baseline's) with Newcombe's interval ``success_diff_low``, ``_high``; and for each
    of :data:`PAIRED_METRICS` the median of the paired differences (point minus baseline)
    ``{m}_diff`` with its exact interval ``{m}_diff_low``, ``{m}_diff_high``, the Wilcoxon
    signed-rank ``{m}_p`` and ``{m}_pairs`` (pairs with both values finite).

    Convergence time is compared as ``min(convergence time, horizon)``: a run that never
    converged counts at its horizon (``time.t_final``). A pair where only one side
    converged then counts, with a difference no larger in size than the true one (the
    other side would have converged after the horizon, if ever): it understates a gain,
    never overstates it. A pair where neither converged differs by zero.
    """
    import pyarrow as pa

    keys, groups = _groups(table)
    if baseline not in set(keys.tolist()):
        raise ValueError(f"baseline point {baseline} has no runs in the table")
    by_point = dict(zip(keys.tolist(), groups, strict=True))
    sample = np.asarray(table["sample"].to_numpy(), dtype=np.int64)
    success = np.asarray(table["success"].to_numpy(zero_copy_only=False), dtype=bool)
    x0, v0 = table["x0"].to_pylist(), table["v0"].to_pylist()
    conv, horizon = _float(table, "convergence_time"), _float(table, "horizon")
    metric = {
        "convergence_time": np.where(np.isfinite(conv), conv, horizon),
        **{k: _float(table, k) for k in PAIRED_METRICS[1:]},
    }
    base_rows = by_point[baseline]
    base_at = dict(zip(sample[base_rows].tolist(), base_rows.tolist(), strict=True))
    cols: dict[str, list] = {}
    counts = {"point", "baseline", "pairs", "starts_differ", "both", "only_point"}
    counts |= {"only_baseline", "neither", *(f"{m}_pairs" for m in PAIRED_METRICS)}
    firsts = []
    for p, rows in by_point.items():
        if p == baseline:
            continue
        here = zip(rows.tolist(), sample[rows].tolist(), strict=True)
        mine = [(r, base_at[s]) for r, s in here if s in base_at]
        a = np.array([r for r, _ in mine], dtype=np.int64)
        b = np.array([q for _, q in mine], dtype=np.int64)
        firsts.append(int(rows[0]))
        cols.setdefault("point", []).append(int(p))
        cols.setdefault("baseline", []).append(int(baseline))
        cols.setdefault("pairs", []).append(len(mine))
        cols.setdefault("starts_differ", []).append(
            sum(x0[i] != x0[j] or v0[i] != v0[j] for i, j in mine)
        )
        mc = mcnemar(success[a], success[b], level)
        for name, v in (
            ("both", mc.both),
            ("only_point", mc.only_a),
            ("only_baseline", mc.only_b),
            ("neither", mc.neither),
            ("mcnemar_p", mc.p_value),
            ("success_diff", mc.difference.estimate),
            ("success_diff_low", mc.difference.low),
            ("success_diff_high", mc.difference.high),
        ):
            cols.setdefault(name, []).append(v)
        for m in PAIRED_METRICS:
            pd = paired_difference(metric[m][a], metric[m][b], level)
            for name, v in (
                (f"{m}_diff", pd.median.estimate),
                (f"{m}_diff_low", pd.median.low),
                (f"{m}_diff_high", pd.median.high),
                (f"{m}_p", pd.p_value),
                (f"{m}_pairs", pd.n),
            ):
                cols.setdefault(name, []).append(v)
    out = {"point": pa.array(cols.pop("point", []), pa.int64())}
    for k in grid_keys:
        out[k] = table[k].take(pa.array(firsts, pa.int64()))
    for k, v in cols.items():
        out[k] = pa.array(v, pa.int64() if k in counts else pa.float64())
    return pa.table(out)


# -- files -------------------------------------------------------------------


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _iv(r: dict, name: str, suffix=_MEDIAN, scale: float = 1.0, fmt: str = "{:.4g}") -> str:
    est, lo, hi = (r[name + s] for s in suffix)
    return Interval(est, lo, hi).text(fmt, scale)


def _unit(name: str) -> str:
    return METRICS[name].unit


def _summary_rows(summ, keys: Sequence[str]) -> tuple[list[str], list[list]]:
    """The readable table of summary.md (and summary.tex): header and rows of cells."""
    head = [
        "point",
        *keys,
        "runs",
        *(o for o in _OUTCOME_COLUMNS),
        "success [95 % CI]",
        f"KM median conv. time ({_CONV_UNIT})",
        f"median final formation error ({_unit('formation_error')})",
        f"control effort ({_unit('control_effort')}): median [CI], mean",
        f"peak ‖u‖ ({_unit('max_control')}): median [CI], mean",
        "trapped [95 % CI]",
    ]
    rows = []
    for r in summ.to_pylist():
        rows.append(
            [
                r["point"],
                *(r[k] for k in keys),
                r["runs"],
                *(r[c] for c in _OUTCOME_COLUMNS.values()),
                _iv(r, "success", ("_rate", "_low", "_high"), 100.0, "{:.1f}") + " %",
                _iv(r, "convergence_km"),
                _iv(r, "formation_error_median", ("", "_low", "_high")),
                f"{_iv(r, 'control_effort_median', ('', '_low', '_high'))}, "
                f"{_fmt(r['control_effort_mean'])}",
                f"{_iv(r, 'max_control_median', ('', '_low', '_high'))}, "
                f"{_fmt(r['max_control_mean'])}",
                _iv(r, "trapped", ("_rate", "_low", "_high"), 100.0, "{:.1f}") + " %",
            ]
        )
    return head, rows


def _paired_rows(paired, keys: Sequence[str]) -> tuple[list[str], list[list]]:
    head = [
        "point",
        *keys,
        "pairs",
        "only point / only baseline",
        "McNemar p",
        "success diff [95 % CI]",
        f"conv. time diff ({_CONV_UNIT}), p",
        f"formation error diff ({_unit('formation_error')}), p",
        f"control effort diff ({_unit('control_effort')}), p",
        f"peak ‖u‖ diff ({_unit('max_control')}), p",
    ]
    rows = []
    for r in paired.to_pylist():
        rows.append(
            [
                r["point"],
                *(r[k] for k in keys),
                r["pairs"],
                f"{r['only_point']} / {r['only_baseline']}",
                r["mcnemar_p"],
                _iv(r, "success_diff", ("", "_low", "_high"), 100.0, "{:+.1f}") + " pp",
                *(
                    f"{_iv(r, f'{m}_diff', ('', '_low', '_high'))}, p {_fmt(r[f'{m}_p'])}"
                    for m in PAIRED_METRICS
                ),
            ]
        )
    return head, rows


def _md_table(head, rows, limit: int = 1000) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows[:limit]:
        lines.append("| " + " | ".join(_fmt(c) for c in r) + " |")
    if len(rows) > limit:
        lines.append(f"\n({len(rows) - limit} more points in the CSV)")
    return lines


def write_summary(
    table,
    plan: SweepPlan,
    out,
    manifest: dict | None = None,
    *,
    plots: bool = True,
    baseline: int = 0,
    latex: bool = False,
) -> list[Path]:
    """Write ``summary.csv``, ``summary.md``, for a paired sweep with random starts and
    several points ``paired.csv``, with ``plots`` ``km.png`` and for 2-D grids heatmap
    PNGs, and with ``latex`` ``summary.tex`` (and ``paired.tex``) into ``out``."""
    import pyarrow.csv as pcsv

    out = Path(out)
    keys = plan.grid_keys
    summ = summarize(table, keys)
    written = [out / "summary.csv", out / "summary.md"]
    atomic_write(out / "summary.csv", lambda f: pcsv.write_csv(summ, f))
    do_paired = plan.paired and plan.samples is not None and plan.n_points > 1
    paired = None
    if do_paired and table.num_rows:
        paired = paired_differences(table, keys, baseline)
        atomic_write(out / "paired.csv", lambda f: pcsv.write_csv(paired, f))
        written.append(out / "paired.csv")
    images = []
    if plots and table.num_rows:
        images.append(_km_figure(table, plan, out))
        if len(_dims(plan)) == 2 and summ.num_rows == plan.n_points:
            images += _heatmaps(summ, plan, out)
            written.append(_heatmap_page(summ, plan, out))
    written += images
    lines = _header(table, plan, manifest or {})
    head, rows = _summary_rows(summ, keys)
    lines += _md_table(head, rows)
    lines += [
        "",
        "Success: outcome `formed` (claim C1: reached t_final within the formation "
        "tolerance). Convergence time: Kaplan-Meier over all runs, a run that never "
        "converged censored at its horizon (`-`: half or more never converged). "
        "Intervals: 95 %; success and trapped rates Wilson, medians exact "
        "(order statistics), KM median Brookmeyer-Crowley.",
    ]
    lines += _paired_section(paired, plan, baseline, keys)
    for img in images:
        lines += ["", f"![{img.stem}]({img.name})"]
    atomic_write(out / "summary.md", ("\n".join(lines) + "\n").encode())
    if latex:
        from ...outputs.latex import booktabs

        tex = booktabs(
            head, rows, caption=f"Sweep of {plan.source}: per grid point", label="tab:sweep"
        )
        atomic_write(out / "summary.tex", tex.encode())
        written.append(out / "summary.tex")
        if paired is not None:
            ph, pr = _paired_rows(paired, keys)
            tex = booktabs(
                ph,
                pr,
                caption=f"Sweep of {plan.source}: paired differences against point {baseline}",
                label="tab:sweep-paired",
            )
            atomic_write(out / "paired.tex", tex.encode())
            written.append(out / "paired.tex")
    return written


def _header(table, plan: SweepPlan, man: dict) -> list[str]:
    lines = [
        f"# Sweep: {plan.source}",
        "",
        f"- scenario sha256 `{plan.scenario_sha256()[:16]}`, formsim "
        f"{man.get('formsim_version', '?')}",
    ]
    for a in plan.zip_axes:
        lines.append(
            f"- zip `{a.key}` = `{a.spec or ','.join(map(str, a.values))}` "
            f"({len(a.values)} settings, advancing together)"
        )
    for a in plan.axes:
        lines.append(
            f"- grid `{a.key}` = `{a.spec or ','.join(map(str, a.values))}` "
            f"({len(a.values)} values)"
        )
    if plan.samples:
        how = (
            "paired: sample s is the same start at every point (common random numbers)"
            if plan.paired
            else "independent: each point draws its own starts"
        )
        lines.append(
            f"- {plan.samples} samples per point, init `{plan.init.text()}`, seed "
            f"{plan.seed}; {how}"
        )
    else:
        lines.append("- one run per point from the scenario's initial state")
    lines.append(
        f"- {plan.n_runs} runs over {plan.n_points} points in "
        f"{man.get('n_blocks', '?')} blocks of {man.get('block_size', '?')}"
    )
    success = np.asarray(table["success"].to_numpy(zero_copy_only=False), dtype=bool)
    w = wilson(int(success.sum()), table.num_rows)
    lines += [
        f"- success (outcome formed): {int(success.sum())}/{table.num_rows} = "
        f"{w.text('{:.1f}', 100.0)} %",
        "",
    ]
    return lines


def _paired_section(paired, plan: SweepPlan, baseline: int, keys) -> list[str]:
    lines = ["", "## Paired differences", ""]
    if not plan.samples:
        return lines + ["One run per point from the scenario's state: no paired statistics."]
    if not plan.paired:
        return lines + [
            "Independent starts per point (`--independent`): the points are not paired, "
            "so no paired differences are computed."
        ]
    if paired is None:
        return lines + ["One grid point: nothing to compare."]
    where = ", ".join(f"{k}={v}" for k, v in zip(keys, plan.points[baseline], strict=True))
    lines += [
        f"Each point against point {baseline}{f' ({where})' if where else ''}, sample by "
        "sample on the same starts. Success: McNemar's exact test on the discordant pairs, "
        "the rate difference (point minus baseline, percentage points) with Newcombe's "
        "interval. Metrics: median of the paired differences (point minus baseline) with "
        "its exact interval and the Wilcoxon signed-rank p. Convergence time: "
        "min(convergence time, horizon), a run that never converged counted at its horizon.",
        "",
    ]
    differ = sum(paired["starts_differ"].to_pylist())
    if differ:
        lines += [
            f"{differ} pair(s) did not share their start (a shared draw invalid at one "
            "point, redrawn; see the `draws` column): they are still paired by sample.",
            "",
        ]
    head, rows = _paired_rows(paired, keys)
    return lines + _md_table(head, rows)


# -- figures -----------------------------------------------------------------


def _dims(plan: SweepPlan) -> list[tuple[str, list[str]]]:
    """The summary's dimensions for heatmaps: the zip as one (its keys joined), then each
    grid axis; each ``(label, tick labels)``."""
    dims = []
    if plan.zip_axes:
        label = " / ".join(a.key for a in plan.zip_axes)
        ticks = [
            "/".join(f"{v:.3g}" for v in vals)
            for vals in zip(*(a.values for a in plan.zip_axes), strict=True)
        ]
        dims.append((label, ticks))
    dims += [(a.key, [f"{v:.3g}" for v in a.values]) for a in plan.axes]
    return dims


def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig


def _km_figure(table, plan: SweepPlan, out: Path) -> Path:
    """``km.png``: the fraction of runs converged by t (1 - the Kaplan-Meier survival
    curve) per grid point, with its pointwise 95 % band; at most 12 points, evenly spread."""
    keys, groups = _groups(table)
    conv, horizon = _float(table, "convergence_time"), _float(table, "horizon")
    pick = np.unique(np.linspace(0, len(keys) - 1, min(len(keys), MAX_KM_CURVES)).round())
    fig = _figure((6.4, 4.2))
    ax = fig.add_subplot()
    t_end = float(np.nanmax(horizon)) if horizon.size else 1.0
    for i in pick.astype(int):
        rows = groups[i]
        km = _km(conv[rows], horizon[rows], LEVEL)
        vals = plan.points[int(keys[i])] if int(keys[i]) < plan.n_points else ()
        name = ", ".join(f"{k}={v:.3g}" for k, v in zip(plan.grid_keys, vals, strict=False))
        label = f"{int(keys[i])}" + (f": {name}" if name else "")
        if km.times.size == 0:  # no run converged
            ax.step([0.0, t_end], [0.0, 0.0], where="post", label=label, lw=1.3)
            continue
        t = np.concatenate([[0.0], km.times, [t_end]])
        f = np.concatenate([[0.0], 1.0 - km.survival, [1.0 - km.survival[-1]]])
        (line,) = ax.step(t, f, where="post", label=label, lw=1.3)
        lo = np.concatenate([[0.0], 1.0 - km.high, [1.0 - km.high[-1]]])
        hi = np.concatenate([[0.0], 1.0 - km.low, [1.0 - km.low[-1]]])
        ax.fill_between(t, lo, hi, step="post", color=line.get_color(), alpha=0.15, lw=0)
    ax.set_xlim(0.0, t_end)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel(f"t ({_CONV_UNIT})")
    ax.set_ylabel("fraction converged (1 − Kaplan–Meier)")
    shown = f" ({len(pick)} of {len(keys)} points)" if len(pick) < len(keys) else ""
    ax.set_title(f"convergence time by grid point{shown}, 95 % band")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = out / "km.png"
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    return path


def _heatmaps(summ, plan: SweepPlan, out: Path) -> list[Path]:
    from matplotlib import colormaps

    (l0, t0), (l1, t1) = _dims(plan)
    shape = (len(t0), len(t1))
    paths = []
    for col, title, fname in (
        ("success_rate", "success rate (formed)", "heatmap_success_rate.png"),
        (
            "convergence_km_median",
            f"Kaplan–Meier median {METRICS['convergence_time'].label} ({_CONV_UNIT})",
            "heatmap_convergence_median.png",
        ),
    ):
        vals = np.array(
            [np.nan if v is None else v for v in summ[col].to_pylist()], dtype=float
        ).reshape(shape)
        fig = _figure((1.2 + 0.55 * shape[1] + 2.0, 1.2 + 0.45 * shape[0] + 0.8))
        ax = fig.add_subplot()
        masked = np.ma.masked_invalid(vals)
        kw = {"vmin": 0.0, "vmax": 1.0} if col == "success_rate" else {}
        cmap = colormaps["viridis"].with_extremes(bad="#cccccc")
        im = ax.imshow(masked, origin="lower", aspect="auto", cmap=cmap, **kw)
        ax.set_xticks(range(shape[1]), t1, rotation=45 if shape[1] > 6 else 0)
        ax.set_yticks(range(shape[0]), t0)
        ax.set_xlabel(l1)
        ax.set_ylabel(l0)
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


def _heatmap_page(summ, plan: SweepPlan, out: Path) -> Path:
    """``summary.html``: the success rate over the two grid axes as one self-contained page
    (an inline SVG, viridis, no script; the page's CSP forbids every request), each cell
    with its counts, Wilson interval and Kaplan-Meier median on hover (its ``<title>``)."""
    import html

    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    from ...outputs.replay import CSP

    (l0, t0), (l1, t1) = _dims(plan)
    rows = summ.to_pylist()
    cw, ch, left, top = 64, 34, 150, 40
    width, height = left + cw * len(t1) + 140, top + ch * len(t0) + 90
    cmap = colormaps["viridis"]
    cells = []
    for k, r in enumerate(rows):
        i, j = divmod(k, len(t1))
        x, y = left + j * cw, top + (len(t0) - 1 - i) * ch  # first value at the bottom
        rate = r.get("success_rate")
        if rate is None:
            fill, text, ink = "#cccccc", "n/a", "#000"
        else:
            fill = to_hex(cmap(rate))
            text, ink = f"{rate:.2f}", "#fff" if rate < 0.5 else "#000"
        med = r.get("convergence_km_median")
        iv = (
            "n/a"
            if rate is None
            else f"{100 * rate:.1f} % [{100 * r['success_low']:.1f}, {100 * r['success_high']:.1f}]"
        )
        tip = (
            f"point {r['point']}: {l0} = {t0[i]}, {l1} = {t1[j]}\n"
            f"formed {r['success']} of {r['runs']}: {iv} (Wilson 95 %)\n"
            f"trapped {r['trapped']}, collision {r['collision']}, diverged {r['diverged']}\n"
            f"KM median convergence time: {'-' if med is None else f'{med:.4g} s'}"
        )
        cells.append(
            f'<g><title>{html.escape(tip)}</title><rect x="{x}" y="{y}" width="{cw}" '
            f'height="{ch}" fill="{fill}" stroke="#fff"/><text x="{x + cw / 2}" '
            f'y="{y + ch / 2 + 4}" fill="{ink}" text-anchor="middle">{text}</text></g>'
        )
    ticks = [
        f'<text x="{left + j * cw + cw / 2}" y="{top + ch * len(t0) + 16}" '
        f'text-anchor="middle">{html.escape(v)}</text>'
        for j, v in enumerate(t1)
    ]
    ticks += [
        f'<text x="{left - 6}" y="{top + (len(t0) - 1 - i) * ch + ch / 2 + 4}" '
        f'text-anchor="end">{html.escape(v)}</text>'
        for i, v in enumerate(t0)
    ]
    bar = "".join(
        f'<rect x="{left + cw * len(t1) + 30}" y="{top + (1 - (q + 1) / 20) * ch * len(t0)}" '
        f'width="14" height="{ch * len(t0) / 20 + 0.5}" fill="{to_hex(cmap((q + 0.5) / 20))}"/>'
        for q in range(20)
    )
    bx = left + cw * len(t1) + 50
    bar += f'<text x="{bx}" y="{top + 10}">1</text>'
    bar += f'<text x="{bx}" y="{top + ch * len(t0)}">0</text>'
    svg = (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        'font-family="sans-serif" font-size="12">'
        f'<text x="{left}" y="22" font-size="14">success rate (outcome formed)</text>'
        + "".join(cells)
        + "".join(ticks)
        + bar
        + f'<text x="{left + cw * len(t1) / 2}" y="{top + ch * len(t0) + 40}" '
        f'text-anchor="middle">{html.escape(l1)}</text>'
        f'<text x="16" y="{top + ch * len(t0) / 2}" '
        f'transform="rotate(-90 16 {top + ch * len(t0) / 2})" text-anchor="middle">'
        f"{html.escape(l0)}</text></svg>"
    )
    page = (
        '<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
        f"<title>formsim sweep: {html.escape(str(plan.source))}</title></head>"
        '<body style="font-family:sans-serif;margin:16px">'
        f'<h1 style="font-size:16px">formsim sweep of {html.escape(str(plan.source))}</h1>'
        f"<p>{summ.num_rows} grid points; hover a cell for its counts, the Wilson 95 % "
        "interval of its success rate and its Kaplan-Meier median convergence time "
        "(summary.md has the full table).</p>"
        f"{svg}</body></html>\n"
    )
    path = out / "summary.html"
    atomic_write(path, page.encode("utf-8"))
    return path

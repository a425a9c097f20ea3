"""The long fuzz campaign: many seeded cases, an outcome table and a CSV of every case.

Run from the repository root (with ``PYTHONPATH=src`` for a checkout)::

    python -m tests.fuzz.campaign --files 600 --seed 1 --jobs 2 --out fuzz-report

It prints the outcome table (outcome -> count, worst first), a table of mutation kind
-> outcome with one example per failing pair, and writes ``fuzz-report/cases.csv``
(one row per case: mutation, outcome, seconds, stderr line) and ``fuzz-report/report.md``.
Reproduce one case with ``--case SEED:INDEX --keep``: its file stays in the output folder.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from threading import Lock

from .contract import OUTCOMES, PASSING, Budget, Verdict, call_cli, check
from .mutations import KINDS, T_CAP, base_data, build_case, dump

__all__ = ["main", "run_campaign", "warm_up", "outcome_table", "kind_table"]

CSV_COLUMNS = (
    "seed",
    "index",
    "builtin",
    "kind",
    "detail",
    "expect",
    "outcome",
    "validate_rc",
    "validate_s",
    "run_rc",
    "run_s",
    "violations",
    "stderr_line",
)


def warm_up(
    folder: Path,
    t_cap: float = T_CAP,
    names: tuple[str, ...] | None = None,
    methods: tuple[str, ...] = ("dopri5", "rk4"),
) -> float:
    """Load (or, on a fresh checkout, compile) the numba kernels outside any budget.

    Runs each built-in (or those in ``names``), capped at ``t_cap`` seconds, once per
    method in ``methods``, so that a case's budget measures formsim and not a first
    compilation. Returns the seconds it took.
    """
    from formsim.scenario import builtin_names

    t0 = time.perf_counter()
    folder.mkdir(parents=True, exist_ok=True)
    for name in names or builtin_names():
        for method in methods:
            data = base_data(name, t_cap)
            data["time"]["method"] = method
            path = folder / f"warm-{name}-{method}.toml"
            path.write_bytes(dump(data))
            args = ["run", str(path), "--out", str(folder / "out"), "--no-plots"]
            call_cli(args, folder, timeout=600, memory_mb=8192)
    return time.perf_counter() - t0


def _row(v: Verdict) -> dict:
    c = v.case

    def rc(call):
        return "skipped" if call is None else ("timeout" if call.rc is None else call.rc)

    def sec(call):
        return "" if call is None else f"{call.seconds:.2f}"

    return {
        "seed": c.seed,
        "index": c.index,
        "builtin": c.builtin,
        "kind": c.kind,
        "detail": c.detail,
        "expect": c.expect,
        "outcome": v.outcome,
        "validate_rc": rc(v.validate),
        "validate_s": sec(v.validate),
        "run_rc": rc(v.run),
        "run_s": sec(v.run),
        "violations": "; ".join(v.violations),
        "stderr_line": v.line,
    }


def run_campaign(
    seed: int,
    indices,
    out: Path,
    *,
    jobs: int = 1,
    budget: Budget | None = None,
    t_cap: float = T_CAP,
    kinds: tuple[str, ...] | None = None,
    keep: bool = False,
    run_rejected_every: int = 1,
    echo=print,
) -> list[Verdict]:
    """Check cases ``(seed, i)`` for ``i`` in ``indices``; write ``out/cases.csv``.

    ``run_rejected_every = k`` runs ``formsim run`` after a ``validate`` exit 2 only for
    the cases with ``index % k == 0`` (1: for all).
    """
    budget = budget or Budget()
    out.mkdir(parents=True, exist_ok=True)
    work = out / "cases" if keep else Path(tempfile.mkdtemp(prefix="formsim-fuzz-"))
    indices = list(indices)
    verdicts: list[Verdict] = []
    lock = Lock()
    t0 = time.perf_counter()
    with open(out / "cases.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, CSV_COLUMNS)
        writer.writeheader()

        def one(i: int) -> None:
            case = build_case(seed, i, t_cap=t_cap, kinds=kinds)
            verdict = check(
                case,
                work / f"{seed}-{i:05d}",
                budget,
                keep=keep,
                run_after_reject=i % run_rejected_every == 0,
            )
            with lock:
                verdicts.append(verdict)
                writer.writerow(_row(verdict))
                fh.flush()
                done = len(verdicts)
                if not verdict.ok:
                    echo(f"[{done}/{len(indices)}] {OUTCOMES[verdict.outcome]}: {case.name}")
                elif done % 50 == 0:
                    echo(f"[{done}/{len(indices)}] {time.perf_counter() - t0:.0f} s")

        with ThreadPoolExecutor(max_workers=jobs) as pool:
            list(pool.map(one, indices))
    if not keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    verdicts.sort(key=lambda v: v.case.index)
    return verdicts


def outcome_table(verdicts: list[Verdict]) -> list[str]:
    """``outcome -> count`` lines, worst first, as in the issue."""
    counts = Counter(v.outcome for v in verdicts)
    width = max(len(d) for d in OUTCOMES.values())
    lines = [f"{'outcome':{width}s}  count", f"{'-' * width}  -----"]
    for key, text in OUTCOMES.items():
        lines.append(f"{text:{width}s}  {counts.get(key, 0):5d}")
    lines.append(f"{'total':{width}s}  {len(verdicts):5d}")
    return lines


def kind_table(verdicts: list[Verdict]) -> list[str]:
    """Markdown: mutation kind -> outcome counts, then one example per failing pair."""
    by_kind: dict[str, Counter] = defaultdict(Counter)
    example: dict[tuple[str, str], Verdict] = {}
    for v in verdicts:
        by_kind[v.case.kind][v.outcome] += 1
        example.setdefault((v.case.kind, v.outcome), v)
    cols = [o for o in OUTCOMES if any(c[o] for c in by_kind.values())]
    lines = ["| kind | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for kind in KINDS:
        if kind in by_kind:
            counts = by_kind[kind]
            lines.append(f"| {kind} | " + " | ".join(str(counts[o] or "") for o in cols) + " |")
    lines += ["", "Examples of each failing (kind, outcome):", ""]
    for (kind, outcome), v in sorted(example.items()):
        if outcome in PASSING:
            continue
        what = v.line or "; ".join(v.violations)
        lines.append(f"- {kind} / {outcome}: `{v.case.name}` -> {what}")
    return lines


def _parse_case(text: str) -> tuple[int, int]:
    seed, _, index = text.partition(":")
    return int(seed), int(index)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tests.fuzz.campaign", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--files", type=int, default=600, help="number of cases (default 600)")
    ap.add_argument("--seed", type=int, default=1, help="campaign seed (default 1)")
    ap.add_argument("--start", type=int, default=0, help="first case index (default 0)")
    ap.add_argument("--out", type=Path, default=Path("fuzz-report"), help="report folder")
    ap.add_argument("-j", "--jobs", type=int, default=1, help="cases checked at once")
    ap.add_argument("--validate-budget", type=float, default=10.0, help="seconds (10)")
    ap.add_argument("--run-budget", type=float, default=30.0, help="seconds (30)")
    ap.add_argument("--memory-mb", type=int, default=4096, help="address space per command")
    ap.add_argument("--t-cap", type=float, default=T_CAP, help="cap on time.t_final (s)")
    ap.add_argument("--kinds", default="", help=f"comma-separated subset of {', '.join(KINDS)}")
    ap.add_argument(
        "--run-rejected-every",
        type=int,
        default=1,
        metavar="K",
        help="after validate exits 2, run only cases with index %% K == 0 (default 1: all)",
    )
    ap.add_argument("--case", action="append", default=[], metavar="SEED:INDEX")
    ap.add_argument("--keep", action="store_true", help="keep every case's folder and outputs")
    ap.add_argument("--no-warm-up", action="store_true", help="skip loading the kernels first")
    args = ap.parse_args(argv)

    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip()) or None
    for k in kinds or ():
        if k not in KINDS:
            ap.error(f"unknown kind {k!r}; choose from {', '.join(KINDS)}")
    budget = Budget(args.validate_budget, args.run_budget, args.memory_mb)
    if not args.no_warm_up:
        secs = warm_up(Path(tempfile.mkdtemp(prefix="formsim-warm-")), args.t_cap)
        print(f"warm-up (kernels loaded or compiled): {secs:.1f} s", file=sys.stderr)

    if args.case:
        for text in args.case:
            seed, index = _parse_case(text)
            case = build_case(seed, index, t_cap=args.t_cap, kinds=kinds)
            folder = args.out / f"case-{seed}-{index}"
            v = check(case, folder, budget, keep=args.keep)
            print(v.explain())
            if args.keep:
                print(f"  file and outputs kept in {folder}/")
        return 0

    t0 = time.perf_counter()
    verdicts = run_campaign(
        args.seed,
        range(args.start, args.start + args.files),
        args.out,
        jobs=args.jobs,
        budget=budget,
        t_cap=args.t_cap,
        kinds=kinds,
        keep=args.keep,
        run_rejected_every=args.run_rejected_every,
        echo=lambda s: print(s, file=sys.stderr, flush=True),
    )
    wall = time.perf_counter() - t0
    head = (
        f"{len(verdicts)} cases, seed {args.seed}, {args.jobs} job(s), budgets "
        f"validate {budget.validate_s:g} s / run {budget.run_s:g} s, "
        f"{budget.memory_mb} MiB, t_final <= {args.t_cap:g} s; "
        f"run after a validate exit 2: every {args.run_rejected_every} case(s) "
        f"({sum(v.run is None for v in verdicts)} runs skipped); wall {wall:.0f} s"
    )
    table = outcome_table(verdicts)
    kinds_md = kind_table(verdicts)
    print(head)
    print("\n".join(table))
    print()
    print("\n".join(kinds_md))
    (args.out / "report.md").write_text(
        f"# Fuzz campaign\n\n{head}\n\n```\n"
        + "\n".join(table)
        + "\n```\n\n"
        + "\n".join(kinds_md)
        + "\n",
        encoding="utf-8",
    )
    print(f"\nwritten to {args.out}/cases.csv and {args.out}/report.md")
    return 0 if all(v.ok for v in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())

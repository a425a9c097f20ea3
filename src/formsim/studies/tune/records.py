"""Trials as formsim reads them back from an Optuna study, and the best of them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["TrialRecord", "trial_records", "best_record"]


@dataclass(frozen=True)
class TrialRecord:
    """One trial as formsim reads it from the storage."""

    number: int
    state: str
    value: float | None
    params: dict
    feasible: bool
    constraints: tuple[float, ...]
    attrs: dict
    error: str | None
    started: str | None
    duration_s: float | None

    @property
    def converged_all(self) -> bool:
        a = self.attrs
        return bool(a) and a.get("converged") == a.get("runs")


def trial_records(study, constraint_names: Sequence[str] | None = None) -> list[TrialRecord]:
    """Every trial of ``study``, in trial-number order; constraints in the order of
    ``constraint_names`` (default: as stored)."""
    out = []
    for t in study.get_trials(deepcopy=False):
        names = t.constraints if constraint_names is None else constraint_names
        cons = tuple(float(t.constraints[n]) for n in names if n in t.constraints)
        complete = t.state.name == "COMPLETE"
        dur = None
        if t.datetime_start is not None and t.datetime_complete is not None:
            dur = (t.datetime_complete - t.datetime_start).total_seconds()
        out.append(
            TrialRecord(
                t.number,
                t.state.name,
                t.value if complete else None,
                dict(t.params),
                complete and all(c <= 0 for c in cons),
                cons,
                dict(t.user_attrs.get("formsim", {})),
                t.user_attrs.get("error"),
                None
                if t.datetime_start is None
                else t.datetime_start.isoformat(timespec="seconds"),
                dur,
            )
        )
    return sorted(out, key=lambda r: r.number)


def best_record(records: Sequence[TrialRecord]) -> TrialRecord | None:
    """The feasible completed trial of least value (the earliest on a tie), or None."""
    ok = [r for r in records if r.feasible and r.value is not None]
    return min(ok, key=lambda r: (r.value, r.number)) if ok else None

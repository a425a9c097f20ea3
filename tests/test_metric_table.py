"""One table of metrics (formsim.metrics.METRICS): every study, table and figure reads it."""

from __future__ import annotations

import pytest

from formsim import load_scenario, simulate
from formsim.metrics import CLAIMS, METRICS, metric_label
from formsim.studies.compare import COLUMNS, METRIC_COLUMNS, table_lines
from formsim.studies.sweep import METRIC_COLUMNS as SWEEP_COLUMNS
from formsim.studies.tune import OBJECTIVES, TRIAL_METRICS


def test_the_table_lists_exactly_the_metrics_a_run_returns():
    r = simulate(load_scenario("paper-b", {"time.t_final": 2.0}))
    assert list(r.metrics) == [*METRICS, "claims"]
    assert tuple(r.metrics["claims"]) == CLAIMS
    for name, m in METRICS.items():
        assert m.label and m.description and "(" not in m.label, name  # unit added apart


def test_units_and_labels():
    assert METRICS["convergence_time"].unit == "s"
    assert METRICS["formation_error"].unit == "m"
    assert METRICS["velocity_disagreement"].unit == "m/s"
    assert METRICS["control_effort"].unit == "m²/s³"
    assert METRICS["max_control"].unit == "m/s²"
    assert metric_label("formation_error") == "final formation error (m)"
    with pytest.raises(KeyError):
        metric_label("no_such_metric")


def test_studies_name_their_metrics_from_the_table():
    for names in (METRIC_COLUMNS, SWEEP_COLUMNS, OBJECTIVES, TRIAL_METRICS):
        assert set(names) <= set(METRICS), names
    heads = {c: (h, u) for c, h, u in COLUMNS}
    for k in METRIC_COLUMNS:
        assert heads[k] == (METRICS[k].label, METRICS[k].unit)
    header = table_lines([])[0]
    assert all(f"| {metric_label(k)} |" in header for k in METRIC_COLUMNS)

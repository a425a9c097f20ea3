"""Errors (errors.py): value errors that carry the offending field."""

from __future__ import annotations

from formsim import FormsimError, ScenarioError


def test_errors_are_value_errors_with_field():
    assert issubclass(FormsimError, ValueError) and issubclass(ScenarioError, FormsimError)
    err = FormsimError("radius", "must be positive").with_prefix("obstacles[2]")
    assert (
        err.field == "obstacles[2].radius" and str(err) == "obstacles[2].radius: must be positive"
    )
    assert FormsimError("[0]", "x").with_prefix("edges").field == "edges[0]"
    assert str(ScenarioError("time.dt", "bad", "f.toml")) == "f.toml: time.dt: bad"

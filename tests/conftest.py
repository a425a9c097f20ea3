"""Fixtures shared by several test files: the built-in scenarios and the paper runs, made once.

The Results here are shared by every test that asks for one, so none may change them:
their arrays are read-only (writing raises ``ValueError``), and when the session ends each
is compared with its fingerprint taken when it was made (metrics, stats, status, message,
the ``u_terms`` arrays), so a test that edits a shared dict fails instead of changing what
later tests read. Scenarios are immutable already.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from types import MappingProxyType

import pytest

import formsim as fs
from formsim.scenario import builtin_names, load_scenario

#: The tolerances of the paper cross-checks: tight enough that dopri5 and scipy's DOP853
#: agree to 1e-6 m over the 30 s of examples A and B.
TIGHT = {"rtol": 1e-10, "atol": 1e-10}


def _arrays(r: fs.Result) -> list:
    arrays = [r.t, r.x, r.v, r.u, r.lyapunov, *r.u_terms.values()]
    if r.u_nominal is not None:
        arrays.append(r.u_nominal)
    if r.event is not None:
        arrays += [r.event.x, r.event.v]
    return arrays


def _fingerprint(r: fs.Result) -> tuple:
    # repr, not ==: a metric that is nan still equals its own repr.
    terms = {name: id(arr) for name, arr in r.u_terms.items()}
    return repr(r.metrics), repr(r.stats), r.status, r.message, terms


def _shared(r: fs.Result) -> Iterator[fs.Result]:
    """Yield ``r`` read-only; after the session, check that no test changed it."""
    for arr in _arrays(r):
        arr.setflags(write=False)
    before = _fingerprint(r)
    yield r
    assert _fingerprint(r) == before, f"a test changed the shared Result of {r.scenario.name}"


@pytest.fixture(scope="session")
def builtin_scenarios() -> Mapping[str, fs.Scenario]:
    """Every built-in scenario by name, loaded once (read-only mapping)."""
    return MappingProxyType({name: load_scenario(name) for name in builtin_names()})


@pytest.fixture(scope="session")
def paper_a_result(builtin_scenarios) -> Iterator[fs.Result]:
    """Example A (no obstacles) with dopri5 at rtol = atol = 1e-10."""
    yield from _shared(fs.simulate(builtin_scenarios["paper-a"], **TIGHT))


@pytest.fixture(scope="session")
def paper_b_result(builtin_scenarios) -> Iterator[fs.Result]:
    """Example B (three obstacles) with dopri5 at rtol = atol = 1e-10."""
    yield from _shared(fs.simulate(builtin_scenarios["paper-b"], **TIGHT))


@pytest.fixture(scope="session")
def paper_b_default(builtin_scenarios) -> Iterator[fs.Result]:
    """Example B as the built-in file runs it (its own method and tolerances)."""
    yield from _shared(fs.simulate(builtin_scenarios["paper-b"]))

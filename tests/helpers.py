"""Data and checks that several test files share (fixtures are in conftest.py).

A plain module, imported as ``helpers``: pytest puts ``tests/`` on ``sys.path`` for its
test files and conftest.py.
"""

from __future__ import annotations

import math
import re
import tomllib

import numpy as np

import formsim as fs
from formsim import Formation
from formsim.scenario import builtin_text

#: The metric keys every Result (and BatchResult) carries.
METRIC_KEYS = {
    "formation_error",
    "velocity_disagreement",
    "convergence_time",
    "min_agent_distance",
    "min_obstacle_clearance",
    "control_effort",
    "lyapunov_initial",
    "lyapunov_final",
    "lyapunov_max_increase",
    "claims",
}

#: The paper's directed ring of four agents (a_ij: agent i receives from j).
RING4 = [[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
#: Desired distances of a regular tetrahedron of side 4 m.
TETRA_H = Formation.shape("tetrahedron", 4, dim=3, side=4.0).distances.tolist()


def pin(field: str, rest: str) -> str:
    """Regex for a message ``"<field>: <rest>"`` or ``"<field> (<value>) ..."``."""
    return re.escape(field) + r":?\s" + rest


def square_h() -> np.ndarray:
    """Desired distances of the paper's square of side 4 m, shape (4, 4), in m."""
    s = 4 * np.sqrt(2)
    return np.array([[0, 4, s, 4], [4, 0, 4, s], [s, 4, 0, 4], [4, s, 4, 0]])


def paper_dict(name: str = "paper-b") -> dict:
    """A built-in scenario as fresh plain data (the caller may change it)."""
    return tomllib.loads(builtin_text(name))


def head_on_pair(**extra) -> dict:
    """Two agents flying at each other; the formation barrier turns them around."""
    d = {
        "name": "head-on",
        "time": {"t_final": 2.0, "dt": 0.01, "method": "dopri5", "rtol": 1e-9, "atol": 1e-9},
        "agents": {"positions": [[0.0, 0.0], [10.0, 0.5]], "velocities": [[5.0, 0.0], [-5.0, 0.0]]},
        "graph": {"kind": "undirected-ring"},
        "formation": {"distances": [[0, 3], [3, 0]]},
        "protocol": {"kernel": "log-inverse-square"},
        "events": {"collision_distance": 1.5},
    }
    d.update(extra)
    return d


def assert_all_finite(r: fs.Result) -> None:
    for name in ("t", "x", "v", "u", "lyapunov"):
        assert np.isfinite(getattr(r, name)).all(), name
    for name, arr in r.u_terms.items():
        assert np.isfinite(arr).all(), name
    if r.event is not None:
        assert np.isfinite(r.event.x).all() and np.isfinite(r.event.v).all()
        assert math.isfinite(r.event.t)
    for key, val in r.metrics.items():
        if key == "claims":
            for c in val.values():
                assert c["value"] is None or math.isfinite(c["value"])
        elif isinstance(val, list):
            assert all(math.isfinite(x) for x in val), key
        elif val is not None:
            assert math.isfinite(val), key


def cli(argv, capsys) -> tuple[int, str, str]:
    """``formsim ARGV`` in this process: (exit code, stdout, stderr)."""
    import pytest

    from formsim.cli import main

    with pytest.raises(SystemExit) as exc:
        main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return exc.value.code, out, err


def extra(module: str):
    """``module`` of an optional extra (jax, optax): skipped with the extra's name when it
    is not installed, unless ``FORMSIM_REQUIRE_JAX=1`` (CI, which installs the extra),
    where its absence is a failure."""
    import importlib
    import os

    import pytest

    if os.environ.get("FORMSIM_REQUIRE_JAX") == "1":
        return importlib.import_module(module)
    return pytest.importorskip(
        module, reason="needs the optional extra: pip install 'formsim[jax]'"
    )

"""A sweep's plan: its grid points and their scenarios, and how its runs form blocks.

Runs are numbered point-major (``run = point * samples + sample``) and cut into blocks
of ``block_size`` consecutive runs; each block is one task (see :mod:`.run`) that calls
:func:`formsim.simulate_batch` once per grid point it touches.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from ...checks import integer
from ...errors import FormsimError
from ..initial_states import DEFAULT_INIT, InitSpec, parse_init
from ..scenarios import build_scenario, data_sha256, jsonable, scenario_data
from .grid import GridAxis, parse_grid

__all__ = ["SweepPlan", "plan_sweep", "default_block_size"]

FORMAT = 1
MIN_BLOCK_RUNS = 1000  # DESIGN.md: ship about 1,000 scenarios per task ...
TARGET_BLOCK_S = 0.5  # ... or at least ~0.5 s of work, so 1 ms of task cost is < 0.2 %
MAX_BLOCK_S = 60.0  # but a kill should lose at most about a minute per worker
BLOCKS_PER_WORKER = 4  # and every worker should get several blocks


@dataclass(eq=False)
class SweepPlan:
    """A validated sweep: the base scenario data, grid axes, samples, seed and init.

    ``scenarios[p]`` is grid point ``p``'s scenario; ``points[p]`` its grid values.
    """

    source: str
    base: dict
    axes: list[GridAxis]
    samples: int | None
    seed: int
    init: InitSpec
    scenarios: list = field(repr=False)
    points: list[tuple] = field(repr=False)

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def per_point(self) -> int:
        return self.samples or 1

    @property
    def n_runs(self) -> int:
        return self.n_points * self.per_point

    @property
    def grid_keys(self) -> list[str]:
        return [a.key for a in self.axes]

    def scenario_text(self) -> str | None:
        try:
            import tomli_w

            return tomli_w.dumps(json.loads(json.dumps(self.base, default=jsonable)))
        except (TypeError, ValueError):
            return None

    def scenario_sha256(self) -> str:
        return data_sha256(self.base)

    def definition(self) -> dict:
        """What a resumed sweep must match (JSON data)."""
        from ... import __version__

        return {
            "format": FORMAT,
            "formsim_version": __version__,
            "scenario_sha256": self.scenario_sha256(),
            "grid": [{"key": a.key, "values": list(a.values)} for a in self.axes],
            "samples": self.samples,
            "seed": self.seed,
            "init": self.init.text(),
        }


def plan_sweep(
    scenario,
    grid=None,
    *,
    samples: int | None = None,
    seed: int | None = None,
    init=None,
    sets: Mapping | None = None,
) -> SweepPlan:
    """Validate a sweep definition and build every grid point's scenario.

    ``scenario`` is a built-in name, a ``.toml`` path or a :class:`Scenario`; ``sets``
    are dotted-key overrides applied to every point (before the grid's). Grid keys are
    applied to the scenario data as :func:`formsim.load_scenario` overrides would be.
    """
    axes = parse_grid(grid)
    if samples is not None:
        samples = integer("--samples", samples, minimum=1)
    elif init is not None and parse_init(init).kind != "scenario":
        raise FormsimError("--init", "draws random initial states, so it needs --samples N")
    seed = integer("--seed", 0 if seed is None else seed, minimum=0)
    init_spec = parse_init(
        init if init is not None else (DEFAULT_INIT if samples is not None else "scenario")
    )
    sets = dict(sets or {})
    for a in axes:
        if a.key in sets:
            raise FormsimError(a.label, f"{a.key!r} is also set with --set; drop one")
    base, source = scenario_data(scenario, sets)
    build_scenario(base, {}, source)
    # Each axis on its own first, so that an error names the axis that caused it.
    for a in axes:
        for v in a.values:
            try:
                build_scenario(base, {a.key: v}, source)
            except FormsimError as exc:
                raise FormsimError(a.label, str(FormsimError(exc.field, exc.reason))) from None
    points = list(itertools.product(*(a.values for a in axes)))
    scenarios = []
    for p, values in enumerate(points):
        over = dict(zip((a.key for a in axes), values, strict=True))
        try:
            scenarios.append(build_scenario(base, over, source))
        except FormsimError as exc:
            where = ", ".join(f"{k}={v!r}" for k, v in over.items())
            raise FormsimError(
                "--grid", f"grid point {p} ({where}): {FormsimError(exc.field, exc.reason)}"
            ) from None
    return SweepPlan(source, base, axes, samples, seed, init_spec, scenarios, points)


# -- blocks ------------------------------------------------------------------


def default_block_size(run_time: float, n_runs: int, workers: int) -> int:
    """Runs per block: ``max(1000, 0.5 s / run_time)``, capped at ``60 s / run_time`` and
    at ``ceil(n_runs / (4 * workers))`` so every worker gets several blocks; at least 1."""
    run_time = max(run_time, 1e-9)
    want = max(MIN_BLOCK_RUNS, math.ceil(TARGET_BLOCK_S / run_time))
    cap = min(
        math.ceil(MAX_BLOCK_S / run_time), math.ceil(n_runs / (BLOCKS_PER_WORKER * max(1, workers)))
    )
    return max(1, min(want, cap))


def _segments(plan: SweepPlan, start: int, stop: int) -> list[tuple]:
    """``(point, values, scenario, sample_start, sample_stop)`` for runs ``[start, stop)``."""
    out = []
    s = plan.per_point
    r = start
    while r < stop:
        p, k = divmod(r, s)
        end = min(stop, (p + 1) * s)
        out.append((p, plan.points[p], plan.scenarios[p], k, k + end - r))
        r = end
    return out


def _task(plan: SweepPlan, block: int, block_size: int) -> dict:
    start = block * block_size
    stop = min(plan.n_runs, start + block_size)
    return {
        "block": block,
        "start": start,
        "stop": stop,
        "seed": plan.seed,
        "init": plan.init,
        "keys": plan.grid_keys,
        "dtypes": [a.dtype for a in plan.axes],
        "segments": _segments(plan, start, stop),
    }

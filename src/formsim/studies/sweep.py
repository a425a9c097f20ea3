"""Parameter sweeps and Monte Carlo: grids of scenarios, seeded initial states, Dask blocks.

A sweep is the product of one or more grid axes (scenario dotted keys, each with a list
of values) times ``samples`` seeded initial states per grid point. Runs are numbered
point-major (``run = point * samples + sample``) and cut into blocks of ``block_size``
consecutive runs; each block is one Dask task that calls :func:`formsim.simulate_batch`
once per grid point it touches and returns a :class:`pyarrow.Table`. The driver writes
each finished block at once as ``parts/block-NNNNNN.parquet`` (temporary name, fsync,
``os.replace``), beside ``manifest.json`` that defines the sweep, so ``resume=True``
computes only the missing blocks. See ``docs/sweeps.md``.

Sample ``s`` of grid point ``p`` draws from ``numpy.random.default_rng(SeedSequence(seed,
spawn_key=(p, s)))``, so results do not depend on the block size or the worker count.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import re
import socket
import sys
import time
import tomllib
import uuid
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormsimError, ScenarioError

__all__ = [
    "GridAxis",
    "InitSpec",
    "SweepPlan",
    "SweepStats",
    "SweepError",
    "parse_grid",
    "parse_grid_option",
    "parse_init",
    "plan_sweep",
    "initial_state",
    "run_sweep",
    "load_results",
    "read_manifest",
    "summarize",
    "write_summary",
    "scenario_data",
    "default_block_size",
    "DEFAULT_INIT",
]

FORMAT = 1
DEFAULT_INIT = "perturb:0.5:0.1"
MIN_BLOCK_RUNS = 1000  # DESIGN.md: ship about 1,000 scenarios per task ...
TARGET_BLOCK_S = 0.5  # ... or at least ~0.5 s of work, so 1 ms of task cost is < 0.2 %
MAX_BLOCK_S = 60.0  # but a kill should lose at most about a minute per worker
BLOCKS_PER_WORKER = 4  # and every worker should get several blocks
MAX_DRAWS = 1000  # redraws of an initial state that starts inside an obstacle
RETRIES = 3

RESERVED = (
    "point",
    "sample",
    "seed",
    "status",
    "success",
    "t_final",
    "formation_error",
    "velocity_disagreement",
    "convergence_time",
    "min_agent_distance",
    "min_obstacle_clearance",
    "control_effort",
    "max_control",
    "lyapunov_max_increase",
    "C1",
    "C2",
    "C3",
    "C4",
    "C5",
    "message",
    "x_final",
    "v_final",
)
FLOAT_METRICS = (
    "formation_error",
    "velocity_disagreement",
    "convergence_time",
    "min_agent_distance",
)
FLOAT_METRICS_2 = ("control_effort", "max_control", "lyapunov_max_increase")
CLAIMS = ("C1", "C2", "C3", "C4", "C5")


class SweepError(RuntimeError):
    """A sweep could not finish (a block failed after its retries, the cluster was lost).

    Every block finished before the failure is saved; ``resume=True`` continues.
    """


# -- grid axes ---------------------------------------------------------------


@dataclass(frozen=True)
class GridAxis:
    """One grid axis: a scenario dotted key and its values (ints or floats).

    ``label`` names the axis in error messages (``--grid protocol.a=1,2`` on the CLI).
    """

    key: str
    values: tuple
    spec: str | None = None
    label: str = ""

    @property
    def dtype(self) -> str:
        return "int64" if all(isinstance(v, int) for v in self.values) else "float64"


_INT = re.compile(r"[+-]?\d+\Z")


def _token(tok: str, label: str) -> int | float:
    tok = tok.strip()
    if not tok:
        raise FormsimError(
            label, "has an empty value; write numbers separated by commas, e.g. 1,5,15"
        )
    if _INT.match(tok):
        return int(tok)
    try:
        val = float(tok)
    except ValueError:
        raise FormsimError(
            label,
            f"{tok!r} is not a number; grid values must be numbers (use --set for other values)",
        ) from None
    if not math.isfinite(val):
        raise FormsimError(label, f"{tok!r} is not finite; grid values must be finite")
    return val


def _count(tok: str, label: str) -> int:
    tok = tok.strip()
    if not _INT.match(tok):
        raise FormsimError(label, f"count {tok!r} must be a whole number >= 1")
    n = int(tok)
    if n < 1:
        raise FormsimError(label, f"count ({n}) must be >= 1; the range is empty")
    return n


def _values_from_text(text: str, label: str) -> tuple:
    text = text.strip()
    if not text:
        raise FormsimError(
            label,
            "is empty; give values such as 1,5,15, a range "
            "START:STOP:COUNT or log:START:STOP:COUNT",
        )
    if ":" not in text:
        return tuple(_token(t, label) for t in text.split(","))
    parts = text.split(":")
    log = parts[0].strip().lower() == "log"
    if log:
        parts = parts[1:]
    if len(parts) != 3:
        raise FormsimError(
            label,
            "malformed range; write START:STOP:COUNT (inclusive, linear) or log:START:STOP:COUNT",
        )
    lo, hi = _token(parts[0], label), _token(parts[1], label)
    n = _count(parts[2], label)
    if n == 1 and lo != hi:
        raise FormsimError(label, "count 1 gives only START; write a single value instead")
    if log:
        if lo <= 0 or hi <= 0:
            raise FormsimError(label, f"log range bounds ({lo:g}, {hi:g}) must be positive")
        return tuple(float(v) for v in np.geomspace(lo, hi, n))
    vals = np.linspace(lo, hi, n)
    if isinstance(lo, int) and isinstance(hi, int) and np.all(vals == np.round(vals)):
        return tuple(int(v) for v in np.round(vals))
    return tuple(float(v) for v in vals)


def _values_from_sequence(seq, label: str) -> tuple:
    out = []
    for v in seq:
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise FormsimError(label, f"{v!r} is not a number; grid values must be numbers")
        if not math.isfinite(v):
            raise FormsimError(label, f"{v!r} is not finite; grid values must be finite")
        out.append(v)
    if not out:
        raise FormsimError(label, "is empty; give at least one value")
    return tuple(out)


def _axis(key: str, values, label: str) -> GridAxis:
    if not isinstance(key, str) or not key.strip():
        raise FormsimError(label, "needs a scenario key such as protocol.a")
    key = key.strip()
    if key in RESERVED:
        raise FormsimError(label, f"{key!r} is not a scenario key")
    spec = None
    if isinstance(values, str):
        spec = values.strip()
        vals = _values_from_text(values, label)
    elif isinstance(values, int | float | np.generic):
        vals = _values_from_sequence([values], label)
    else:
        try:
            seq = list(values)
        except TypeError:
            raise FormsimError(
                label, "must be a list of numbers or a range string such as '0.5:5:10'"
            ) from None
        vals = _values_from_sequence(seq, label)
    if len(set(vals)) != len(vals):
        dup = next(v for v in vals if vals.count(v) > 1)
        raise FormsimError(label, f"repeats the value {dup!r}; each value may appear once")
    return GridAxis(key, vals, spec, label)


def parse_grid_option(text: str) -> GridAxis:
    """One ``--grid KEY=VALUES`` option: ``a=1,5,15``, ``a=0.5:5:10``, ``a=log:0.01:10:9``."""
    label = f"--grid {text}"
    key, sep, values = text.partition("=")
    if not sep:
        raise FormsimError(label, "must look like KEY=VALUES, e.g. protocol.a=0.5:5:10")
    return _axis(key, values, label)


def parse_grid(grid) -> list[GridAxis]:
    """Grid axes from a mapping ``{key: values}`` (values: a list or a range string), or
    from a sequence of :class:`GridAxis` / ``"KEY=VALUES"`` strings. Order is kept; the
    last axis varies fastest."""
    if grid is None:
        return []
    if isinstance(grid, Mapping):
        axes = [_axis(k, v, f"grid[{k!r}]") for k, v in grid.items()]
    elif isinstance(grid, str):
        axes = [parse_grid_option(grid)]
    else:
        axes = [a if isinstance(a, GridAxis) else parse_grid_option(a) for a in grid]
    seen = set()
    for a in axes:
        if a.key in seen:
            raise FormsimError(a.label, f"the key {a.key!r} appears in two grid axes; merge them")
        seen.add(a.key)
    return axes


# -- initial states ----------------------------------------------------------


@dataclass(frozen=True)
class InitSpec:
    """How each sample's initial state is drawn (see :func:`parse_init`)."""

    kind: str  # "scenario", "perturb", "box" or "around"
    params: tuple[float, ...] = ()

    def text(self) -> str:
        return ":".join([self.kind, *(repr(float(p)) for p in self.params)])


def parse_init(text: str | InitSpec | None) -> InitSpec:
    """Parse an ``--init`` spec.

    ``scenario``
        The scenario's own initial state, unchanged (no randomness).
    ``perturb:SX[:SV]``
        Scenario positions plus N(0, SX^2) per coordinate (m), velocities plus
        N(0, SV^2) (m/s; SV omitted = 0). The default is ``perturb:0.5:0.1``.
    ``box:LO:HI[:VLO:VHI]``
        Positions uniform in [LO, HI] per coordinate; velocities uniform in
        [VLO, VHI] per coordinate, or the scenario's velocities if omitted.
    ``around:W[:SV]``
        The formation's realisation (``formation.points``) centred on the mean of
        the scenario's positions, plus U(-W, W) per coordinate; velocities the
        scenario's plus N(0, SV^2).
    """
    if isinstance(text, InitSpec):
        return text
    if text is None:
        text = DEFAULT_INIT
    label = f"--init {text}"
    parts = [p.strip() for p in str(text).split(":")]
    kind, raw = parts[0].lower(), parts[1:]
    arity = {"scenario": (0,), "perturb": (1, 2), "box": (2, 4), "around": (1, 2)}
    if kind not in arity:
        raise FormsimError(
            label,
            "unknown distribution; use scenario, perturb:SX[:SV], "
            "box:LO:HI[:VLO:VHI] or around:W[:SV]",
        )
    if len(raw) not in arity[kind]:
        raise FormsimError(
            label, f"{kind} takes {' or '.join(map(str, arity[kind]))} numbers separated by ':'"
        )
    vals = [float(_token(r, label)) for r in raw]
    if kind in ("perturb", "around") and any(v < 0 for v in vals):
        raise FormsimError(label, "spreads must be non-negative")
    if kind == "box":
        if vals[1] < vals[0] or (len(vals) == 4 and vals[3] < vals[2]):
            raise FormsimError(label, "each upper bound must be >= its lower bound")
    if kind == "perturb" and len(vals) == 1:
        vals.append(0.0)
    if kind == "around" and len(vals) == 1:
        vals.append(0.0)
    return InitSpec(kind, tuple(vals))


def _rng(seed: int, point: int, sample: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(point, sample)))


def _draw(scenario, init: InitSpec, rng) -> tuple[np.ndarray, np.ndarray]:
    x, v = scenario.positions, scenario.velocities
    shape = x.shape
    p = init.params
    if init.kind == "perturb":
        return x + p[0] * rng.standard_normal(shape), v + p[1] * rng.standard_normal(shape)
    if init.kind == "box":
        xs = rng.uniform(p[0], p[1], size=shape)
        vs = rng.uniform(p[2], p[3], size=shape) if len(p) == 4 else v.copy()
        return xs, vs
    if init.kind == "around":
        pts = scenario.formation.points
        base = pts - pts.mean(axis=0) + x.mean(axis=0)
        return (base + rng.uniform(-p[0], p[0], size=shape), v + p[1] * rng.standard_normal(shape))
    raise AssertionError(init.kind)  # pragma: no cover


def initial_state(
    scenario, init, seed: int, point: int, sample: int
) -> tuple[np.ndarray, np.ndarray]:
    """The initial ``(x0, v0)``, each ``(n, d)``, of sample ``sample`` at grid point ``point``.

    Draws from ``default_rng(SeedSequence(seed, spawn_key=(point, sample)))``: positions
    first, then velocities. A draw that starts an agent inside an obstacle (or two
    agents within ``events.collision_distance``) is redrawn from the same generator, up
    to 1000 times, so the distribution is conditioned on a valid start.
    """
    from ..scenario import check_start

    init = parse_init(init)
    if init.kind == "scenario":
        return np.array(scenario.positions), np.array(scenario.velocities)
    rng = _rng(seed, point, sample)
    for _ in range(MAX_DRAWS):
        x0, v0 = _draw(scenario, init, rng)
        try:
            check_start(x0, scenario.obstacles, scenario.collision_distance)
        except ScenarioError:
            continue
        return x0, v0
    raise FormsimError(
        f"--init {init.text()}",
        f"no valid start (outside every obstacle) "
        f"in {MAX_DRAWS} draws at grid point {point}, sample {sample}; "
        "narrow the distribution",
    )


# -- the plan ----------------------------------------------------------------


def _jsonable(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _build(data: dict, overrides: Mapping, source: str):
    from ..scenario import scenario_from_dict, set_dotted

    d = copy.deepcopy(data)
    try:
        for key, value in overrides.items():
            set_dotted(d, key, value)
        return scenario_from_dict(d)
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason, source) from None


def scenario_data(scenario, sets: Mapping | None = None) -> tuple[dict, str]:
    """The TOML data of ``scenario`` (a built-in name, a ``.toml`` path or a
    :class:`~formsim.Scenario`) with the dotted-key ``sets`` applied, and its source name
    for error messages. Shared by sweeps and tuning."""
    from ..scenario import Scenario, read_source, set_dotted

    if isinstance(scenario, Scenario):
        source = f"{scenario.name} (Scenario object)"
        data = scenario.to_dict()
    else:
        text, source = read_source(scenario)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError("", f"not valid TOML ({exc}); check the syntax", source) from None
    base = copy.deepcopy(data)
    try:
        for k, v in (sets or {}).items():
            set_dotted(base, k, v)
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason, source) from None
    return base, source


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

            return tomli_w.dumps(json.loads(json.dumps(self.base, default=_jsonable)))
        except (TypeError, ValueError):
            return None

    def scenario_sha256(self) -> str:
        canon = json.dumps(self.base, sort_keys=True, default=_jsonable)
        return hashlib.sha256(canon.encode()).hexdigest()

    def definition(self) -> dict:
        """What a resumed sweep must match (JSON data)."""
        from .. import __version__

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
        if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples < 1:
            raise FormsimError("--samples", f"({samples!r}) must be a whole number >= 1")
        samples = int(samples)
    elif init is not None and parse_init(init).kind != "scenario":
        raise FormsimError("--init", "draws random initial states, so it needs --samples N")
    if seed is None:
        seed = 0
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise FormsimError("--seed", f"({seed!r}) must be a whole number >= 0")
    seed = int(seed)
    init_spec = parse_init(
        init if init is not None else (DEFAULT_INIT if samples is not None else "scenario")
    )
    sets = dict(sets or {})
    for a in axes:
        if a.key in sets:
            raise FormsimError(a.label, f"{a.key!r} is also set with --set; drop one")
    base, source = scenario_data(scenario, sets)
    _build(base, {}, source)
    # Each axis on its own first, so that an error names the axis that caused it.
    for a in axes:
        for v in a.values:
            try:
                _build(base, {a.key: v}, source)
            except FormsimError as exc:
                raise FormsimError(a.label, str(FormsimError(exc.field, exc.reason))) from None
    points = list(itertools.product(*(a.values for a in axes)))
    scenarios = []
    for p, values in enumerate(points):
        over = dict(zip((a.key for a in axes), values, strict=True))
        try:
            scenarios.append(_build(base, over, source))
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


def _schema(keys: Sequence[str], dtypes: Sequence[str]):
    import pyarrow as pa

    f64 = pa.float64()
    fields = [pa.field("point", pa.int64(), nullable=False)]
    fields += [
        pa.field(k, pa.int64() if t == "int64" else f64, nullable=False)
        for k, t in zip(keys, dtypes, strict=True)
    ]
    fields += [
        pa.field("sample", pa.int64(), nullable=False),
        pa.field("seed", pa.int64(), nullable=False),
        pa.field("status", pa.string(), nullable=False),
        pa.field("success", pa.bool_(), nullable=False),
        pa.field("t_final", f64, nullable=False),
    ]
    fields += [pa.field(k, f64) for k in FLOAT_METRICS]
    fields += [pa.field("min_obstacle_clearance", f64)]
    fields += [pa.field(k, f64) for k in FLOAT_METRICS_2]
    fields += [pa.field(c, pa.bool_(), nullable=False) for c in CLAIMS]
    fields += [
        pa.field("message", pa.string(), nullable=False),
        pa.field("x_final", pa.list_(f64), nullable=False),
        pa.field("v_final", pa.list_(f64), nullable=False),
    ]
    return pa.schema(fields)


def _nullable(a) -> Any:
    import pyarrow as pa

    a = np.asarray(a, dtype=float)
    return pa.array(a, type=pa.float64(), mask=np.isnan(a))


def _list_column(arr: np.ndarray):
    import pyarrow as pa

    flat = arr.reshape(arr.shape[0], -1)
    offsets = np.arange(flat.shape[0] + 1, dtype=np.int32) * flat.shape[1]
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.ravel(), pa.float64()))


def _segment_table(task: dict, seg: tuple, schema):
    import pyarrow as pa

    from ..simulate import simulate_batch

    point, values, scenario, s0, s1 = seg
    states = [initial_state(scenario, task["init"], task["seed"], point, s) for s in range(s0, s1)]
    x0 = np.stack([s[0] for s in states])
    v0 = np.stack([s[1] for s in states])
    br = simulate_batch(scenario, x0, v0)
    b = s1 - s0
    m = br.metrics
    clear = np.asarray(m["min_obstacle_clearance"], dtype=float)
    if clear.ndim == 2:
        clear = clear.min(axis=1) if clear.shape[1] else np.full(b, np.nan)
    conv = np.asarray(m["convergence_time"], dtype=float)
    status = np.asarray(br.status).astype(str)
    cols = {"point": pa.array(np.full(b, point, dtype=np.int64))}
    for key, dtype, val in zip(task["keys"], task["dtypes"], values, strict=True):
        cols[key] = pa.array(np.full(b, val, dtype=dtype))
    cols["sample"] = pa.array(np.arange(s0, s1, dtype=np.int64))
    cols["seed"] = pa.array(np.full(b, task["seed"], dtype=np.int64))
    cols["status"] = pa.array(status.tolist(), pa.string())
    cols["success"] = pa.array((status == "ok") & ~np.isnan(conv))
    cols["t_final"] = pa.array(np.asarray(br.t_final, dtype=float))
    for k in FLOAT_METRICS:
        cols[k] = _nullable(m[k])
    cols["min_obstacle_clearance"] = _nullable(clear)
    for k in FLOAT_METRICS_2:
        cols[k] = _nullable(m[k])
    for c in CLAIMS:
        cols[c] = pa.array(np.asarray(m["claims"][c]["holds"], dtype=bool))
    cols["message"] = pa.array(list(br.messages), pa.string())
    cols["x_final"] = _list_column(np.asarray(br.x_final, dtype=float))
    cols["v_final"] = _list_column(np.asarray(br.v_final, dtype=float))
    return pa.Table.from_pydict(cols, schema=schema)


def _run_block(task: dict) -> dict:
    """Run one block (in a worker): one :func:`simulate_batch` call per grid point."""
    import pyarrow as pa

    t0 = time.perf_counter()
    schema = _schema(task["keys"], task["dtypes"])
    tables = [_segment_table(task, seg, schema) for seg in task["segments"]]
    table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    return {
        "block": task["block"],
        "table": table,
        "compute_s": time.perf_counter() - t0,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    }


def _warm(scenario) -> int:
    """Import the engine in a worker and run one short run (pays any JIT compile)."""
    from ..simulate import simulate_batch

    simulate_batch(scenario, scenario.positions[None], scenario.velocities[None])
    return os.getpid()


def _time_one_run(plan: SweepPlan) -> float:
    """Seconds per run, from timed runs at the first and last grid points (after a warm-up)."""
    from ..simulate import simulate_batch

    times = []
    for i, p in enumerate(dict.fromkeys((0, plan.n_points - 1))):
        sc = plan.scenarios[p]
        x0, v0 = initial_state(sc, plan.init, plan.seed, p, 0)
        if i == 0:
            simulate_batch(sc, x0[None], v0[None])
        t0 = time.perf_counter()
        simulate_batch(sc, x0[None], v0[None])
        times.append(time.perf_counter() - t0)
    return float(np.mean(times))


# -- files -------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - not every platform opens directories
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _atomic_write(path: Path, write: Callable) -> None:
    """Write ``path`` via a temporary name in the same directory, fsync, then rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _write_part(path: Path, table, info: dict) -> None:
    import pyarrow.parquet as pq

    meta = {b"formsim.block": json.dumps(info).encode()}
    table = table.replace_schema_metadata(meta)
    _atomic_write(path, lambda f: pq.write_table(table, f))


def _part_name(block: int, n_blocks: int) -> str:
    width = max(6, len(str(max(0, n_blocks - 1))))
    return f"block-{block:0{width}d}.parquet"


def read_manifest(out) -> dict:
    """The ``manifest.json`` of a sweep directory."""
    path = Path(out) / "manifest.json"
    try:
        return json.loads(path.read_text("utf-8"))
    except FileNotFoundError:
        raise FormsimError(str(out), "no manifest.json here; not a sweep directory") from None
    except (OSError, ValueError) as exc:
        raise FormsimError(str(path), f"cannot read the manifest ({exc})") from None


def load_results(out):
    """All finished blocks of a sweep directory as one table, in run order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    man = read_manifest(out)
    parts = Path(out) / "parts"
    tables = []
    for b in range(man["n_blocks"]):
        path = parts / _part_name(b, man["n_blocks"])
        if path.exists():
            tables.append(pq.read_table(path).replace_schema_metadata(None))
    if not tables:
        return _schema(
            [g["key"] for g in man["grid"]], [g["dtype"] for g in man["grid"]]
        ).empty_table()
    return pa.concat_tables(tables)


def _done_blocks(parts: Path, man: dict) -> set[int]:
    """Blocks whose part file exists and holds the expected number of rows."""
    import pyarrow.parquet as pq

    done = set()
    n_blocks, bs, n_runs = man["n_blocks"], man["block_size"], man["n_runs"]
    for b in range(n_blocks):
        path = parts / _part_name(b, n_blocks)
        if not path.exists():
            continue
        try:
            rows = pq.read_metadata(path).num_rows
        except Exception:  # noqa: BLE001 - unreadable: compute it again
            continue
        if rows == min(bs, n_runs - b * bs):
            done.add(b)
    return done


@contextmanager
def _locked(out: Path):
    out.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no lock
        yield
        return
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FormsimError(
                str(out),
                "another sweep is writing to this directory; wait for it or choose another --out",
            ) from None
        yield
    finally:
        os.close(fd)


# -- cluster -----------------------------------------------------------------


@contextmanager
def _client(workers: int | None, scheduler):
    import logging

    import dask
    from distributed import Client, LocalCluster

    if isinstance(scheduler, Client):
        yield scheduler, 0.0
        return
    t0 = time.perf_counter()
    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise FormsimError(
                "--scheduler",
                f"cannot connect to {scheduler} ({exc}); start "
                "it with `dask scheduler` or check the address",
            ) from None
        try:
            yield client, time.perf_counter() - t0
        finally:
            client.close()
        return
    # The workers' statistical profiler samples the running thread every 10 ms and cost
    # up to ~25 % of block time here; a sweep has no use for it.
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
    try:
        client = Client(cluster)
        try:
            yield client, time.perf_counter() - t0
        finally:
            client.close()
    finally:
        cluster.close()


def _worker_threads(client) -> int:
    return max(1, sum(client.nthreads().values()))


# -- running -----------------------------------------------------------------


@dataclass
class SweepStats:
    """Timings of one :func:`run_sweep` call (seconds)."""

    n_runs: int = 0
    n_blocks: int = 0
    block_size: int = 0
    blocks_computed: int = 0
    blocks_resumed: int = 0
    workers: int = 0
    run_time_estimate: float | None = None
    setup_s: float = 0.0  # cluster start (or connect) and worker warm-up
    wall_s: float = 0.0  # first submit to last block written
    compute_s: float = 0.0  # sum over computed blocks of in-worker block time
    block_compute_s: list = field(default_factory=list)

    @property
    def overhead(self) -> float | None:
        """``1 - compute_s / (wall_s * workers)``: the share of worker time not spent in
        blocks (scheduling, transfer, writing, idle tail)."""
        if self.wall_s <= 0 or not self.workers:
            return None
        return 1.0 - self.compute_s / (self.wall_s * self.workers)


def run_sweep(
    scenario,
    grid=None,
    *,
    samples: int | None = None,
    seed: int | None = None,
    init=None,
    sets: Mapping | None = None,
    workers: int | None = None,
    scheduler=None,
    out=None,
    resume: bool = False,
    block_size: int | None = None,
    progress: bool = False,
    plots: bool = True,
    retries: int = RETRIES,
    return_stats: bool = False,
):
    """Run a sweep and return its results as a :class:`pyarrow.Table`, one row per run.

    Parameters
    ----------
    scenario
        A built-in name, a ``.toml`` path or a :class:`formsim.Scenario`.
    grid
        ``{dotted_key: values}``; values a list of numbers or a range string
        (``"0.5:5:10"`` linear inclusive, ``"log:0.01:10:9"``, ``"1,5,15"``). Several
        keys form their product (last key fastest).
    samples, seed, init
        ``samples`` random initial states per grid point from ``init`` (default
        ``"perturb:0.5:0.1"``, see :func:`parse_init`), seeded by ``seed`` (default 0).
        Without ``samples``: one run per point from the scenario's own state.
    sets
        Dotted-key overrides applied to every point.
    workers, scheduler
        ``workers`` local processes (a ``LocalCluster``, one thread each; default the
        CPU count; ``0`` runs the blocks in this process without Dask), or
        ``scheduler``: the address of a running Dask scheduler (``"tcp://host:8786"``)
        or a ``distributed.Client``.
    out, resume
        A directory for ``manifest.json``, ``parts/`` and the summaries. An existing
        sweep there is continued only with ``resume=True``, and only if its manifest
        matches this definition.
    block_size
        Runs per task (default: see :func:`default_block_size`).
    progress, plots
        A tqdm bar on stderr; heatmaps for 2-D grids.
    retries
        Dask retries per block (on top of rescheduling after a lost worker).
    return_stats
        Also return a :class:`SweepStats`.
    """
    plan = plan_sweep(scenario, grid, samples=samples, seed=seed, init=init, sets=sets)
    if scheduler is not None and workers is not None:
        raise FormsimError(
            "--workers",
            "give either --workers (a local cluster) or --scheduler (an existing one), not both",
        )
    if workers is None and scheduler is None:
        workers = (
            len(os.sched_getaffinity(0))
            if hasattr(os, "sched_getaffinity")
            else (os.cpu_count() or 1)
        )
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 0
    ):
        raise FormsimError("--workers", f"({workers!r}) must be a whole number >= 0")
    if block_size is not None and (
        isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1
    ):
        raise FormsimError("--block-size", f"({block_size!r}) must be a whole number >= 1")
    stats = SweepStats(n_runs=plan.n_runs)
    if out is None:
        if resume:
            raise FormsimError("--resume", "needs an output directory (--out)")
        table = _execute(plan, None, None, workers, scheduler, block_size, progress, retries, stats)
    else:
        out = Path(out)
        with _locked(out):
            table = _execute(
                plan, out, resume, workers, scheduler, block_size, progress, retries, stats
            )
            write_summary(table, plan, out, read_manifest(out), plots=plots)
    return (table, stats) if return_stats else table


def _check_resume(man: dict, new: dict, block_size: int | None, out: Path) -> None:
    old = {k: man.get(k) for k in new}
    # The manifest's grid entries also carry spec and dtype; compare keys and values.
    old["grid"] = [{"key": g.get("key"), "values": g.get("values")} for g in man.get("grid") or []]
    diff = [k for k in new if json.dumps(old[k]) != json.dumps(new[k])]
    if block_size is not None and block_size != man.get("block_size"):
        diff.append("block_size")
    if diff:
        what = "; ".join(
            f"{k}: {json.dumps(old.get(k, man.get(k)))} there, "
            f"{json.dumps(new.get(k, block_size))} here"
            for k in diff
        )
        if len(what) > 400:
            what = what[:400] + "..."
        raise FormsimError(
            "--resume",
            f"{out}/manifest.json was written for a different "
            f"sweep ({what}); repeat the original definition or use a new "
            "--out",
        )


def _execute(plan, out, resume, workers, scheduler, block_size, progress, retries, stats):
    import pyarrow as pa

    new_def = plan.definition()
    man = None
    if out is not None:
        parts = out / "parts"
        if (out / "manifest.json").exists():
            if not resume:
                raise FormsimError(
                    str(out),
                    "already holds a sweep; pass --resume to finish it, or choose another --out",
                )
            man = read_manifest(out)
            _check_resume(man, new_def, block_size, out)
        parts.mkdir(parents=True, exist_ok=True)
        # Temporary files of an interrupted write (see _atomic_write); never complete.
        for pattern in (".block-*.tmp", ".manifest.json.*.tmp", ".summary.*.tmp", ".heatmap_*.tmp"):
            for stale in (parts if pattern.startswith(".block") else out).glob(pattern):
                stale.unlink(missing_ok=True)
    done: set[int] = set()
    if man is not None:
        done = _done_blocks(parts, man)
    all_done = man is not None and len(done) == man["n_blocks"]

    results: dict[int, Any] = {}
    with _maybe_client(workers, scheduler, all_done) as (client, setup_s):
        nworkers = _worker_threads(client) if client is not None else max(1, workers or 1)
        stats.workers = nworkers if client is not None else 0
        if man is None:
            if block_size is None:
                stats.run_time_estimate = _time_one_run(plan)
                block_size = default_block_size(stats.run_time_estimate, plan.n_runs, nworkers)
            man = {
                **new_def,
                "source": plan.source,
                "scenario_toml": plan.scenario_text(),
                "grid": [
                    {"key": a.key, "values": list(a.values), "spec": a.spec, "dtype": a.dtype}
                    for a in plan.axes
                ],
                "block_size": block_size,
                "n_blocks": math.ceil(plan.n_runs / block_size),
                "n_points": plan.n_points,
                "n_runs": plan.n_runs,
                "runs": "run = point * samples + sample; block b holds runs "
                "[b * block_size, (b + 1) * block_size)",
                "rng": "numpy default_rng(SeedSequence(seed, spawn_key=(point, sample)))",
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            }
            if out is not None:
                _atomic_write(
                    out / "manifest.json",
                    lambda f: f.write(json.dumps(man, indent=2).encode() + b"\n"),
                )
        block_size = man["block_size"]
        n_blocks = man["n_blocks"]
        stats.block_size, stats.n_blocks = block_size, n_blocks
        stats.blocks_resumed = len(done)
        todo = [b for b in range(n_blocks) if b not in done]
        if todo and client is not None:
            t0 = time.perf_counter()
            try:
                client.run(_warm, plan.scenarios[0])
            except Exception as exc:  # noqa: BLE001 - a worker without formsim, say
                raise SweepError(
                    f"the workers could not run a simulation ({type(exc).__name__}"
                    f": {exc}); install the same formsim on every worker"
                ) from exc
            setup_s += time.perf_counter() - t0
        stats.setup_s = setup_s
        bar = _bar(plan.n_runs, sum(_rows(b, block_size, plan.n_runs) for b in done), progress)
        t0 = time.perf_counter()
        try:
            for res in _completed(client, plan, todo, block_size, retries):
                b = res["block"]
                if out is not None:
                    info = {
                        "block": b,
                        "runs": [b * block_size, b * block_size + res["table"].num_rows],
                        "compute_s": res["compute_s"],
                        "worker": res["worker"],
                    }
                    _write_part(parts / _part_name(b, n_blocks), res["table"], info)
                else:
                    results[b] = res["table"]
                stats.blocks_computed += 1
                stats.compute_s += res["compute_s"]
                stats.block_compute_s.append(res["compute_s"])
                bar.update(res["table"].num_rows)
        finally:
            bar.close()
        stats.wall_s = time.perf_counter() - t0 if todo else 0.0
    if out is not None:
        return load_results(out)
    return pa.concat_tables([results[b] for b in sorted(results)])


def _rows(b: int, block_size: int, n_runs: int) -> int:
    return min(block_size, n_runs - b * block_size)


@contextmanager
def _maybe_client(workers, scheduler, nothing_to_do: bool):
    if nothing_to_do or (scheduler is None and workers == 0):
        yield None, 0.0
        return
    with _client(workers, scheduler) as (client, setup_s):
        yield client, setup_s


def _bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=initial,
        unit="run",
        desc="sweep",
        file=sys.stderr,
        disable=not enabled,
        smoothing=0.05,
        dynamic_ncols=True,
    )


def _completed(client, plan: SweepPlan, todo: list[int], block_size: int, retries: int):
    """Yield block results as they finish (in order of completion)."""
    if client is None:
        for b in todo:
            yield _run_block(_task(plan, b, block_size))
        return
    from distributed import as_completed

    token = uuid.uuid4().hex[:12]
    futures = {
        client.submit(
            _run_block,
            _task(plan, b, block_size),
            retries=retries,
            key=f"formsim-block-{b}-{token}",
            pure=False,
        ): b
        for b in todo
    }
    try:
        for fut in as_completed(list(futures)):
            if fut.status == "error":
                b = futures[fut]
                exc = fut.exception()
                if isinstance(exc, FormsimError):
                    raise exc
                raise SweepError(
                    f"block {b} failed: {type(exc).__name__}: {exc}; the "
                    "finished blocks are saved, rerun with --resume"
                ) from exc
            res = fut.result()
            fut.release()
            yield res
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:
            try:
                client.cancel(pending)
            except Exception:  # noqa: BLE001 - the cluster may already be gone
                pass


# -- summaries ---------------------------------------------------------------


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
        k: []
        for k in (
            "runs",
            "ok",
            "collision",
            "diverged",
            "success",
            "success_rate",
            "convergence_median",
            "convergence_p90",
        )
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
        typ = (
            pa.int64() if k in ("runs", "ok", "collision", "diverged", "success") else pa.float64()
        )
        out[k] = pa.array(v, typ)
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
    _atomic_write(out / "summary.csv", lambda f: pcsv.write_csv(summ, f))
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
        "median conv. time (s)",
        "p90 conv. time (s)",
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
    _atomic_write(out / "summary.md", lambda f: f.write(text.encode()))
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
        ("convergence_median", "median convergence time (s)", "heatmap_convergence_median.png"),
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
        _atomic_write(path, lambda f, fig=fig: fig.savefig(f, format="png", dpi=110))
        paths.append(path)
    return paths

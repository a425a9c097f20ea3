"""Scenarios: validated, immutable descriptions of one simulation.

:func:`scenario_from_dict` validates plain data in the TOML schema
(:mod:`formsim.scenario.schema`) and builds a :class:`Scenario`; every error names
the key path and the fix. Files and built-ins are read by :mod:`formsim.scenario.files`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..checks import real_array
from ..errors import FormsimError, ScenarioError
from ..model.formation import SHAPES, Formation, shape_points
from ..model.graph import KINDS, Graph
from ..model.obstacles import Obstacle
from ..model.potentials import KERNELS
from ..protocols.build import PROTOCOL_NAMES, PROTOCOL_OPTIONS
from .schema import (
    GENERATOR_KEYS,
    SCHEMA,
    _integer,
    _number,
    _require,
    _string,
    check_keys,
    unknown_key,
)

__all__ = [
    "Scenario",
    "TimeConfig",
    "ProtocolConfig",
    "Actuator",
    "Reference",
    "scenario_from_dict",
    "check_start",
]

METHOD_NAMES = ("rk4", "dopri5")


@dataclass(frozen=True)
class TimeConfig:
    """``[time]``: horizon, output interval and integrator.

    ``dt`` is the output interval and, for ``rk4``, the step. ``method`` is
    ``"rk4"``, ``"dopri5"`` or ``"scipy:<name>"``.
    """

    t_final: float
    dt: float
    method: str = "dopri5"
    rtol: float = 1e-8
    atol: float = 1e-8
    max_steps: int = 10_000_000


@dataclass(frozen=True)
class ProtocolConfig:
    """``[protocol]``: the law and its gains.

    ``name`` is ``"paper"`` (Wang & Li 2020, eq. 16), ``"linear-consensus"`` or
    ``"olfati-saber"``, optionally with ``"+cbf"`` for the safety filter. ``a``,
    ``beta``, ``gamma`` and ``kernel`` are the paper's; ``options`` holds each rival's
    parameters (``{"olfati-saber": {"d": 4.0, ...}, "cbf": {...}}``), only as given.
    """

    name: str = "paper"
    a: float = 2.5
    beta: float = 15.0
    gamma: float = 4.0
    kernel: Any = "log-inverse-square"
    options: dict = field(default_factory=dict)

    @property
    def base(self) -> str:
        """The nominal protocol's name, without ``+cbf``."""
        return self.name.removesuffix("+cbf")

    @property
    def cbf(self) -> bool:
        return self.name.endswith("+cbf")

    def option(self, protocol: str, key: str):
        """A rival protocol's parameter, or its default (``None``: derived at build time)."""
        default, _ = PROTOCOL_OPTIONS[protocol][key]
        return self.options.get(protocol, {}).get(key, default)


@dataclass(frozen=True)
class Actuator:
    """``[actuator]``: saturation ``‖u_i‖ <= u_max`` (``"norm"``) or per component."""

    u_max: float | None = None
    saturation: str = "norm"


@dataclass(frozen=True)
class Reference:
    """``[reference]``: the departure term ``u_i^r = -k_r (v_i - v_ref(t))`` on ``agents``.

    ``velocity`` is ``(d,)`` (constant) or ``(K, d)`` knots at ``times`` ``(K,)``
    of a piecewise-linear schedule.
    """

    velocity: np.ndarray
    gain: float
    agents: tuple[int, ...]
    times: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Scenario:
    """One simulation, fully resolved and validated.

    Attributes
    ----------
    positions, velocities : ndarray, shape (n, d)
        Initial state, in m and m/s.
    graph : Graph
    formation : Formation
    pairs : {"all", "graph"}
        Which pairs the formation law sums over (docs/equations.md §5).
    obstacles : tuple of Obstacle
    reference : Reference or None
    collision_distance : float
        Agents closer than this end the run as a collision; 0 turns the check off.
    formation_tolerance, velocity_tolerance : float
        Thresholds of ``convergence_time`` and claims C1, C2.
    """

    name: str
    time: TimeConfig
    positions: np.ndarray
    velocities: np.ndarray
    graph: Graph
    formation: Formation
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    actuator: Actuator = field(default_factory=Actuator)
    pairs: str = "all"
    obstacles: tuple[Obstacle, ...] = ()
    reference: Reference | None = None
    collision_distance: float = 0.0
    formation_tolerance: float = 0.05
    velocity_tolerance: float = 0.05
    description: str = ""

    @property
    def n(self) -> int:
        return self.positions.shape[0]

    @property
    def dim(self) -> int:
        return self.positions.shape[1]

    def replace(self, **changes) -> Scenario:
        """A copy with fields replaced (``time=...``, ``positions=...``), re-validated."""
        return scenario_from_dict(_merge(self.to_dict(), _changes_to_dict(changes)))

    def with_state(self, positions, velocities) -> Scenario:
        """A copy with another initial state ``(n, d)`` each, validated like a file's."""
        x = real_array("agents.positions", positions, ndim=2)
        v = real_array("agents.velocities", velocities, ndim=2)
        for name, arr in (("agents.positions", x), ("agents.velocities", v)):
            if arr.shape != self.positions.shape:
                raise ScenarioError(
                    name,
                    f"must have shape {self.n} x {self.dim}, got {arr.shape[0]} x {arr.shape[1]}",
                )
        check_start(x, self.obstacles, self.collision_distance)
        x.setflags(write=False)
        v.setflags(write=False)
        return replace(self, positions=x, velocities=v)

    def replace_protocol(self, name: str, **options) -> Scenario:
        """A copy run under another protocol, e.g. ``replace_protocol("paper+cbf")``.

        ``options`` are per-protocol tables: ``olfati_saber={"d": 3.0}``, ``cbf={...}``.
        """
        d = self.to_dict()
        d["protocol"]["name"] = name
        for key, table in options.items():
            key = key.replace("_", "-")
            d["protocol"][key] = {**d["protocol"].get(key, {}), **table}
        return scenario_from_dict(d)

    def with_time(self, **changes) -> Scenario:
        """A copy with ``[time]`` fields replaced, e.g. ``with_time(rtol=1e-10)``."""
        return replace(self, time=_time_from_dict({**self.time.__dict__, **changes}, ""))

    def to_dict(self) -> dict:
        """The scenario as plain data in the TOML schema, fully resolved."""
        kernel = self.protocol.kernel
        if not isinstance(kernel, str):
            raise FormsimError(
                "protocol.kernel",
                "a user kernel object cannot be written "
                "to TOML; use a named kernel to save the scenario",
            )
        d: dict[str, Any] = {"name": self.name}
        if self.description:
            d["description"] = self.description
        d["time"] = {k: v for k, v in self.time.__dict__.items()}
        d["agents"] = {"positions": self.positions.tolist(), "velocities": self.velocities.tolist()}
        d["graph"] = {"adjacency": self.graph.adjacency.tolist()}
        d["formation"] = {"distances": self.formation.distances.tolist(), "pairs": self.pairs}
        d["protocol"] = {k: v for k, v in self.protocol.__dict__.items() if k != "options"}
        for key, opts in self.protocol.options.items():
            if opts:
                d["protocol"][key] = dict(opts)
        if self.actuator.u_max is not None:
            d["actuator"] = {"u_max": self.actuator.u_max, "saturation": self.actuator.saturation}
        if self.obstacles:
            d["obstacles"] = [
                {
                    "center": o.center.tolist(),
                    "radius": o.radius,
                    "detection_radius": o.detection_radius,
                }
                for o in self.obstacles
            ]
        if self.reference is not None:
            ref = self.reference
            d["reference"] = {
                "velocity": ref.velocity.tolist(),
                "gain": ref.gain,
                "agents": list(ref.agents),
            }
            if ref.times is not None:
                d["reference"]["times"] = ref.times.tolist()
        d["events"] = {"collision_distance": self.collision_distance}
        d["metrics"] = {
            "formation_tolerance": self.formation_tolerance,
            "velocity_tolerance": self.velocity_tolerance,
        }
        return d

    def to_toml(self) -> str:
        """TOML text that :func:`load_scenario` reads back to an identical scenario.

        Arrays of numbers are written as a human would: a vector on one line
        (``center = [12.0, 2.6]``), a matrix one row per line, aligned
        (``adjacency = [[0, 1],`` / ``             [1, 0]]``), not one number per line
        as :func:`tomli_w.dumps` writes them. Each number is written as tomli_w writes
        it (``str``: the shortest text that reads back to the same float).
        """
        import re
        import uuid

        import tomli_w

        def scalar(v) -> bool:
            return isinstance(v, int | float)  # bool is an int: written true/false below

        def text(v) -> str:
            return ("true" if v else "false") if isinstance(v, bool) else str(v)

        def row(values) -> str:
            return "[" + ", ".join(text(v) for v in values) + "]"

        arrays: dict[str, list] = {}
        tag = uuid.uuid4().hex  # placeholders no scenario string can equal

        def inline(obj) -> str:
            return row(obj) if all(scalar(v) for v in obj) else row_of_rows(obj)

        def row_of_rows(obj) -> str:
            return "[" + ", ".join(row(r) for r in obj) + "]"

        def mark(obj):
            """Replace each vector or matrix of numbers by a placeholder string."""
            if isinstance(obj, dict):
                return {k: mark(v) for k, v in obj.items()}
            if isinstance(obj, list) and obj:
                flat = all(scalar(v) for v in obj)
                matrix = all(isinstance(r, list) and r and all(scalar(v) for v in r) for r in obj)
                if flat or matrix:
                    key = f"@@{tag}-{len(arrays)}@@"
                    arrays[key] = obj
                    return key
                return [mark(v) for v in obj]
            return obj

        out = []
        for line in tomli_w.dumps(mark(self.to_dict())).splitlines(keepends=True):
            name, sep, value = line.partition(" = ")
            key = value.strip().strip('"')
            if sep and key in arrays:
                obj = arrays[key]
                if all(scalar(v) for v in obj):
                    value = row(obj)
                else:
                    pad = "\n" + " " * (len(name) + 4)
                    value = "[" + ("," + pad).join(row(r) for r in obj) + "]"
                line = f"{name}{sep}{value}\n"
            out.append(line)
        # the rest sit inside inline tables ({ center = [12.0, 2.6], ... }): one line each
        placeholder = re.compile(f'"(@@{tag}-\\d+@@)"')
        return placeholder.sub(lambda m: inline(arrays[m.group(1)]), "".join(out))


def _time_from_dict(t: dict, where: str = "time") -> TimeConfig:
    w = where or "time"
    t_final = _number(t, "t_final", w, positive=True)
    dt = _number(t, "dt", w, positive=True)
    if dt > t_final:
        raise ScenarioError(f"{w}.dt", f"({dt:g}) must not exceed t_final ({t_final:g})")
    method = t.get("method", "dopri5")
    if not isinstance(method, str) or not (
        method in METHOD_NAMES or (method.startswith("scipy:") and len(method) > 6)
    ):
        raise ScenarioError(
            f"{w}.method",
            f"unknown method {method!r}; use 'rk4', 'dopri5' "
            "or 'scipy:<name>' such as 'scipy:DOP853'",
        )
    if method.startswith("scipy:"):
        import scipy.integrate

        cls = getattr(scipy.integrate, method[6:], None)
        if not (isinstance(cls, type) and issubclass(cls, scipy.integrate.OdeSolver)):
            raise ScenarioError(
                f"{w}.method",
                f"scipy has no solver {method[6:]!r}; use RK45, RK23, DOP853, Radau, BDF or LSODA",
            )
    rtol = _number(t, "rtol", w, 1e-8, positive=True)
    atol = _number(t, "atol", w, 1e-8, positive=True)
    max_steps = _integer(t, "max_steps", w, 10_000_000, minimum=1)
    return TimeConfig(t_final, dt, method, rtol, atol, max_steps)


def _dims(agents: dict, formation: dict) -> tuple[int, int]:
    """The agent count and dimension implied by ``[agents]`` (and the formation)."""
    pos = agents.get("positions")
    if isinstance(pos, list):
        arr = real_array("agents.positions", pos, ndim=2)
        if arr.shape[0] < 1 or arr.shape[1] < 1:
            raise ScenarioError("agents.positions", "needs at least one agent with coordinates")
        if "count" in agents and agents["count"] != arr.shape[0]:
            raise ScenarioError(
                "agents.count",
                f"({agents['count']}) disagrees with the "
                f"{arr.shape[0]} rows of agents.positions; remove one",
            )
        return arr.shape[0], arr.shape[1]
    if pos is None and "count" not in agents:
        raise ScenarioError(
            "agents.positions",
            "missing required key (or give agents.count "
            "and a generator: positions = { box = [[lo...], [hi...]] })",
        )
    if "count" in agents:
        n = _integer(agents, "count", "agents", minimum=1)
    elif "template" in formation:
        n = len(formation["template"])
    else:
        raise ScenarioError(
            "agents.count", "missing required key: a generated start needs the number of agents"
        )
    dim = _integer(agents, "dim", "agents", 0, minimum=1) if "dim" in agents else 0
    if not dim:
        if isinstance(pos, dict) and "box" in pos:
            box = real_array("agents.positions.box", pos["box"], ndim=2)
            dim = box.shape[1]
        elif "template" in formation:
            dim = real_array("formation.template", formation["template"], ndim=2).shape[1]
        else:
            dim = 2
    return n, dim


def _generate(
    spec, n: int, dim: int, rng: np.random.Generator, formation: Formation, where: str
) -> np.ndarray:
    """Initial positions or velocities: explicit rows, or a seeded generator table."""
    if isinstance(spec, list):
        arr = real_array(where, spec, ndim=2)
        if arr.shape != (n, dim):
            raise ScenarioError(
                where,
                f"must have shape {n} x {dim} ({n} agents in {dim}-D), "
                f"got {arr.shape[0]} x {arr.shape[1]}",
            )
        return arr
    if not isinstance(spec, dict):
        raise ScenarioError(
            where,
            "must be a list of rows, or a generator table such as { box = [[lo...], [hi...]] }",
        )
    for key in spec:
        if key not in GENERATOR_KEYS:
            raise unknown_key(key, GENERATOR_KEYS, where + ".")
    if "box" in spec:
        box = real_array(f"{where}.box", spec["box"], ndim=2)
        if box.shape != (2, dim):
            raise ScenarioError(
                f"{where}.box",
                f"must be [[lo...], [hi...]] with {dim} coordinates each, got shape {box.shape}",
            )
        if (box[1] < box[0]).any():
            raise ScenarioError(f"{where}.box", "each upper bound must be >= its lower bound")
        return rng.uniform(box[0], box[1], size=(n, dim))
    if "around" in spec:
        if spec["around"] != "formation":
            raise ScenarioError(f"{where}.around", "the only supported value is 'formation'")
        noise = _number(spec, "noise", where, 0.0, nonnegative=True)
        center = real_array(f"{where}.center", spec.get("center", [0.0] * dim), ndim=1)
        if center.size != dim:
            raise ScenarioError(f"{where}.center", f"needs {dim} coordinates")
        return formation.points + center + noise * rng.standard_normal((n, dim))
    raise ScenarioError(where, "a generator table needs 'box' or 'around'")


def _graph_from_dict(g: dict, n: int) -> Graph:
    given = [k for k in ("adjacency", "edges", "kind") if k in g]
    if len(given) != 1:
        raise ScenarioError(
            "graph",
            "give exactly one of adjacency, edges or kind"
            + (f" (got {', '.join(given)})" if given else ""),
        )
    try:
        if "adjacency" in g:
            arr = real_array("graph.adjacency", g["adjacency"], ndim=2)
            if arr.shape != (n, n):
                raise ScenarioError(
                    "graph.adjacency",
                    f"must be {n} x {n} for {n} agents, got {arr.shape[0]} x {arr.shape[1]}",
                )
            return Graph(arr)
        if "edges" in g:
            if not isinstance(g["edges"], list):
                raise ScenarioError("graph.edges", "must be a list of [from, to(, weight)]")
            return Graph.from_edges(n, g["edges"])
        kind = _string(g, "kind", "graph", choices=KINDS)
        weight = _number(g, "weight", "graph", 1.0, positive=True)
        return Graph.kind(kind, n, weight=weight)
    except ScenarioError:
        raise
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason) from None


def _formation_from_dict(f: dict, n: int, dim: int) -> Formation:
    given = [k for k in ("distances", "template", "shape") if k in f]
    if len(given) != 1:
        raise ScenarioError(
            "formation",
            "give exactly one of distances, template or shape"
            + (f" (got {', '.join(given)})" if given else ""),
        )
    for key in ("side", "columns", "angle"):
        if key in f and "shape" not in f:
            raise ScenarioError(f"formation.{key}", "only applies with formation.shape")
    if "distances" in f:
        h = real_array("formation.distances", f["distances"], ndim=2)
        if h.shape != (n, n):
            raise ScenarioError(
                "formation.distances",
                f"must be {n} x {n} for {n} agents, got {h.shape[0]} x {h.shape[1]}",
            )
        return Formation(h, dim)
    if "template" in f:
        p = real_array("formation.template", f["template"], ndim=2)
        if p.shape != (n, dim):
            raise ScenarioError(
                "formation.template",
                f"must have shape {n} x {dim} "
                f"({n} agents in {dim}-D), got {p.shape[0]} x {p.shape[1]}",
            )
        return Formation.from_points(p)
    shape = _string(f, "shape", "formation", choices=SHAPES)
    side = _number(f, "side", "formation", 1.0, positive=True)
    columns = _integer(f, "columns", "formation", minimum=1) if "columns" in f else None
    angle = _number(f, "angle", "formation", 90.0, positive=True)
    pts = shape_points(shape, n, side=side, columns=columns, angle=angle)
    if pts.shape[1] > dim:
        raise ScenarioError(
            "formation.shape",
            f"a {shape} needs {pts.shape[1]}-D agents, but agents live in {dim}-D",
        )
    return Formation.from_points(
        np.pad(pts, ((0, 0), (0, dim - pts.shape[1]))), field="formation.shape"
    )


def _protocol_from_dict(p: dict) -> ProtocolConfig:
    choices = PROTOCOL_NAMES + tuple(f"{n}+cbf" for n in PROTOCOL_NAMES)
    name = _string(p, "name", "protocol", "paper", choices=choices)
    a = _number(p, "a", "protocol", 2.5, nonnegative=True)
    beta = _number(p, "beta", "protocol", 15.0, nonnegative=True)
    gamma = _number(p, "gamma", "protocol", 4.0, nonnegative=True)
    kernel = p.get("kernel", "log-inverse-square")
    if isinstance(kernel, str):
        kernel = _string(p, "kernel", "protocol", "log-inverse-square", choices=tuple(KERNELS))
    options = {}
    for proto, spec in PROTOCOL_OPTIONS.items():
        given = p.get(proto, {})
        where = f"protocol.{proto}"
        options[proto] = {
            k: _number(given, k, where, positive=spec[k][1], nonnegative=not spec[k][1])
            for k in given
        }
    return ProtocolConfig(name, a, beta, gamma, kernel, {k: v for k, v in options.items() if v})


def _actuator_from_dict(a: dict) -> Actuator:
    if not a:
        return Actuator()
    u_max = _number(a, "u_max", "actuator", positive=True)
    mode = _string(a, "saturation", "actuator", "norm", choices=("norm", "component"))
    return Actuator(u_max, mode)


def scenario_from_dict(data: dict) -> Scenario:
    """Validate plain data in the TOML schema and build a :class:`Scenario`.

    Raises
    ------
    ScenarioError
        Naming the key path of the first problem found.
    """
    try:
        return _scenario_from_dict(data)
    except ScenarioError:
        raise
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason) from None


def _scenario_from_dict(data: dict) -> Scenario:
    if not isinstance(data, dict):
        raise ScenarioError("", "a scenario must be a table of sections")
    data = copy.deepcopy(data)
    check_keys(data, SCHEMA)
    name = _string(data, "name", "")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError("description", "expected a string")
    time = _time_from_dict(_require(data, "time", ""))
    agents = _require(data, "agents", "")
    fsec = _require(data, "formation", "")
    n, dim = _dims(agents, fsec)
    formation = _formation_from_dict(fsec, n, dim)
    seed = _integer(agents, "seed", "agents", 0)
    rng = np.random.default_rng(seed)
    positions = _generate(
        _require(agents, "positions", "agents"), n, dim, rng, formation, "agents.positions"
    )
    vel_spec = agents.get("velocities", [[0.0] * dim for _ in range(n)])
    velocities = _generate(vel_spec, n, dim, rng, formation, "agents.velocities")
    graph = _graph_from_dict(_require(data, "graph", ""), n)
    pairs = _string(fsec, "pairs", "formation", "all", choices=("all", "graph"))
    protocol = _protocol_from_dict(data.get("protocol", {}))
    actuator = _actuator_from_dict(data.get("actuator", {}))
    obstacles = []
    for k, ob in enumerate(data.get("obstacles", [])):
        where = f"obstacles[{k}]"
        for key in ("center", "radius", "detection_radius"):
            _require(ob, key, where)
        obstacle = Obstacle(ob["center"], ob["radius"], ob["detection_radius"], field=where)
        if obstacle.dim != dim:
            raise ScenarioError(
                f"{where}.center", f"has {obstacle.dim} coordinates but agents live in {dim}-D"
            )
        obstacles.append(obstacle)
    reference = None
    if "reference" in data:
        rsec = data["reference"]
        raw = _require(rsec, "velocity", "reference")
        times = None
        if "times" in rsec:
            vel = real_array("reference.velocity", raw, ndim=2)
            times = real_array("reference.times", rsec["times"], ndim=1)
            if times.size != vel.shape[0] or times.size < 1:
                raise ScenarioError(
                    "reference.times",
                    f"has {times.size} entries but "
                    f"reference.velocity has {vel.shape[0]} rows; give one "
                    "time per velocity row",
                )
            if (np.diff(times) <= 0).any():
                raise ScenarioError("reference.times", "must be strictly increasing")
            times.setflags(write=False)
        else:
            vel = real_array("reference.velocity", raw, ndim=1)
        if vel.shape[-1] != dim:
            raise ScenarioError(
                "reference.velocity",
                f"needs {dim} components for {dim}-D agents, got {vel.shape[-1]}",
            )
        gain = _number(rsec, "gain", "reference", 1.0, nonnegative=True)
        who = rsec.get("agents", "all")
        if who == "all":
            who = list(range(n))
        if not isinstance(who, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in who
        ):
            raise ScenarioError(
                "reference.agents", 'must be "all" or a list of agent indices (from 0)'
            )
        for i in who:
            if not 0 <= i < n:
                raise ScenarioError("reference.agents", f"agent {i} is out of range 0..{n - 1}")
        vel.setflags(write=False)
        reference = Reference(vel, gain, tuple(sorted(set(who))), times)
    collision_distance = _number(
        data.get("events", {}), "collision_distance", "events", 0.0, nonnegative=True
    )
    msec = data.get("metrics", {})
    ftol = _number(msec, "formation_tolerance", "metrics", 0.05, positive=True)
    vtol = _number(msec, "velocity_tolerance", "metrics", 0.05, positive=True)
    check_start(positions, obstacles, collision_distance)
    positions.setflags(write=False)
    velocities.setflags(write=False)
    return Scenario(
        name=name,
        time=time,
        positions=positions,
        velocities=velocities,
        graph=graph,
        formation=formation,
        protocol=protocol,
        actuator=actuator,
        pairs=pairs,
        obstacles=tuple(obstacles),
        reference=reference,
        collision_distance=collision_distance,
        formation_tolerance=ftol,
        velocity_tolerance=vtol,
        description=description,
    )


def check_start(x: np.ndarray, obstacles, collision_distance: float) -> None:
    for k, ob in enumerate(obstacles):
        clear = ob.clearance(x)
        i = int(np.argmin(clear))
        if clear[i] <= 0:
            dist = clear[i] + ob.radius
            raise ScenarioError(
                f"agents.positions[{i}]",
                f"agent {i} starts inside "
                f"obstacles[{k}] (distance {dist:.4g} <= radius {ob.radius:g});"
                " move it out or shrink the obstacle",
            )
    if x.shape[0] > 1:
        d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
        d[np.diag_indices_from(d)] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] == 0:
            raise ScenarioError(
                "agents.positions",
                f"agents {min(i, j)} and {max(i, j)} "
                "start at the same point, where the formation potential is "
                "infinite; move one of them",
            )
        if d[i, j] <= collision_distance:
            raise ScenarioError(
                "agents.positions",
                f"agents {min(i, j)} and {max(i, j)} start "
                f"{d[i, j]:.4g} apart, within events.collision_distance "
                f"({collision_distance:g}); spread them out",
            )


def _merge(base: dict, changes: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _changes_to_dict(changes: dict) -> dict:
    out: dict[str, Any] = {}
    for k, v in changes.items():
        if k in ("positions", "velocities"):
            out.setdefault("agents", {})[k] = np.asarray(v).tolist()
        elif k == "time" and isinstance(v, TimeConfig):
            out["time"] = dict(v.__dict__)
        elif k == "obstacles":
            out["obstacles"] = [
                {
                    "center": o.center.tolist(),
                    "radius": o.radius,
                    "detection_radius": o.detection_radius,
                }
                for o in v
            ]
        else:
            raise FormsimError(
                k,
                "replace() takes positions, velocities, time or obstacles; "
                "edit to_dict() for other changes",
            )
    return out

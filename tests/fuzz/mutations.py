"""Named, seeded mutations of the built-in scenarios.

Every case is fully determined by ``(seed, index)`` (and the list of kinds drawn from):
its generator is ``numpy.random.default_rng(SeedSequence(seed, spawn_key=(index,)))``,
which picks a built-in, a mutation kind and then the mutation's own choices. A case's
:attr:`Case.name` says which mutation of which built-in it is, e.g.
``1:17 paper-b type-swap: graph.adjacency[0][3] = true``.

Before mutating, each built-in's horizon is capped (``time.t_final <= t_cap``) so that
a valid mutant runs in about a second; mutations that target ``[time]`` override it.

Kinds (:data:`KINDS`): type swaps, non-finite and extreme values, huge TOML integers,
ragged and deep arrays, huge sizes, special paths, states on the boundary, removed
required keys, unknown keys and start generators.
"""

from __future__ import annotations

import copy
import re
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from formsim.scenario import SCHEMA, builtin_names, builtin_text, scenario_from_dict
from formsim.scenario.schema import GENERATOR_KEYS

__all__ = ["KINDS", "Case", "Raw", "build_case", "build_cases", "materialize", "T_CAP"]

#: Default cap on ``time.t_final`` of the mutated built-ins, in s.
T_CAP = 0.5

Key = tuple[str | int, ...]


@dataclass(frozen=True)
class Raw:
    """TOML text written verbatim where a value goes (``inf``, a 10,000-deep array)."""

    text: str
    label: str = ""


@dataclass(frozen=True)
class Case:
    """One mutated scenario file and what a correct answer to it may look like.

    Attributes
    ----------
    seed, index
        The case is ``build_case(seed, index)``.
    builtin, kind, detail
        Which built-in, which mutation kind, and what exactly was changed.
    content
        The file's bytes (unused for the ``fifo``, ``devzero``, ``directory``,
        ``missing`` and ``symlink-loop`` paths).
    path_kind
        How the file is put on disk and named on the command line (``"file"``: a
        regular ``case.toml`` given by absolute path).
    keys
        Names an exit-2 message may use for the culprit; ``"{file}"`` stands for the
        file's name. A message names the key when it contains one of them (see
        ``contract.names_key``).
    expect
        ``"reject"`` when the input is invalid (exit 2 is the only right answer),
        ``"either"`` when a finished run (exit 0 or 1) is right too.
    """

    seed: int
    index: int
    builtin: str
    kind: str
    detail: str
    content: bytes
    path_kind: str = "file"
    keys: tuple[str, ...] = ()
    expect: str = "either"

    @property
    def name(self) -> str:
        return f"{self.seed}:{self.index} {self.builtin} {self.kind}: {self.detail}"


@dataclass
class _Mut:
    detail: str
    keys: tuple[str, ...]
    expect: str = "either"
    path_kind: str = "file"
    content: bytes | None = None


# --------------------------------------------------------------------------- paths


def fmt(path: Key) -> str:
    """``("obstacles", 1, "center", 0)`` -> ``"obstacles[1].center[0]"``."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def key_of(path: Key) -> str:
    """The key an error should name: the path without its trailing array indices."""
    path = tuple(path)
    while path and isinstance(path[-1], int):
        path = path[:-1]
    return fmt(path)


def _get(data, path: Key):
    for part in path:
        data = data[part]
    return data


def _put(data, path: Key, value) -> None:
    _get(data, path[:-1])[path[-1]] = value


def _drop(data, path: Key) -> None:
    del _get(data, path[:-1])[path[-1]]


def _walk(node, path: Key = ()) -> Iterator[tuple[Key, Any]]:
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _walk(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _walk(v, (*path, i))


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _numbers(data) -> list[tuple[Key, Any]]:
    return [(p, v) for p, v in _walk(data) if _is_number(v)]


def _strings(data) -> list[tuple[Key, Any]]:
    return [(p, v) for p, v in _walk(data) if isinstance(v, str) and p != ("description",)]


def _arrays(data, ndim: int | None = None) -> list[tuple[Key, list]]:
    """Arrays of numbers (not arrays of tables), optionally of one nesting depth."""
    out = []
    for p, v in _walk(data):
        if not isinstance(v, list) or not v or any(isinstance(e, dict) for e in v):
            continue
        depth = 2 if all(isinstance(e, list) for e in v) else 1
        if ndim is None or depth == ndim:
            out.append((p, v))
    return out


def _tables(data) -> list[tuple[Key, dict]]:
    return [(p, v) for p, v in _walk(data) if isinstance(v, dict) and p]


def _pick(rng: np.random.Generator, seq):
    seq = list(seq)
    return seq[int(rng.integers(len(seq)))]


def show(value, limit: int = 60) -> str:
    """A short TOML-like rendering of a value, for a case's detail."""
    if isinstance(value, Raw):
        text = value.label or value.text
    elif isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = '"' + value + '"'
    elif isinstance(value, dict):
        inner = ", ".join(f"{k} = {show(v)}" for k, v in value.items())
        text = "{ " + inner + " }" if inner else "{}"
    elif isinstance(value, list):
        text = "[" + ", ".join(show(v) for v in value) + "]"
    elif isinstance(value, int) and abs(value) >= 10**21:
        digits = len(str(abs(value)))
        sign = "-" if value < 0 else ""
        text = (
            f"{sign}10**{digits - 1} (as a TOML integer)"
            if str(abs(value)).rstrip("0") == "1"
            else f"{sign}<{digits}-digit integer>"
        )
    else:
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------- text


def dump(data: dict) -> bytes:
    """TOML bytes of ``data``; :class:`Raw` values are written verbatim."""
    raws: dict[str, str] = {}

    def sub(node):
        if isinstance(node, Raw):
            token = f"__FUZZRAW{len(raws)}__"
            raws[token] = node.text
            return token
        if isinstance(node, dict):
            return {k: sub(v) for k, v in node.items()}
        if isinstance(node, list):
            return [sub(v) for v in node]
        return node

    text = tomli_w.dumps(sub(data))
    for token, raw in raws.items():
        text = text.replace(f'"{token}"', raw)
    return text.encode("utf-8")


def base_data(builtin: str, t_cap: float = T_CAP) -> dict:
    """A built-in as plain data, with ``time.t_final`` capped at ``t_cap`` seconds."""
    data = tomllib.loads(builtin_text(builtin))
    time = data["time"]
    if time["t_final"] > t_cap:
        time["t_final"] = t_cap
    time["dt"] = min(time["dt"], time["t_final"] / 10)
    return data


class _Ctx:
    """The base scenario, resolved once on demand (start positions, obstacles, size)."""

    def __init__(self, builtin: str, data: dict):
        self.builtin = builtin
        self._data = copy.deepcopy(data)
        self._sc = None

    @property
    def scenario(self):
        if self._sc is None:
            self._sc = scenario_from_dict(self._data)
        return self._sc


# --------------------------------------------------------------------------- kinds


def type_swap(data: dict, rng, ctx) -> _Mut:
    """A string, bool, table or array where a number goes, and the other way round."""
    pools = {
        "number": _numbers(data),
        "string": _strings(data),
        "array": _arrays(data),
        "table": _tables(data),
    }
    cat = _pick(rng, ["number", "number", "string", "array", "table"])
    path, value = _pick(rng, pools[cat])
    if cat == "number":
        new = _pick(rng, [str(value), True, False, {"value": value}, [value], ""])
    elif cat == "string":
        new = _pick(rng, [3, 3.5, True, [value], {"value": value}])
    elif cat == "array":
        new = _pick(rng, [1.0, "1.0", True, {"value": 1.0}])
    else:
        new = _pick(rng, [3, "x", [1.0, 2.0], True])
    _put(data, path, new)
    return _Mut(f"{fmt(path)} = {show(new)}", (key_of(path),), "reject")


def non_finite(data: dict, rng, ctx) -> _Mut:
    """``inf``, ``-inf`` or ``nan`` where a number goes."""
    path, _ = _pick(rng, _numbers(data))
    new = Raw(_pick(rng, ["inf", "-inf", "+inf", "nan", "-nan"]))
    _put(data, path, new)
    return _Mut(f"{fmt(path)} = {new.text}", (key_of(path),), "reject")


EXTREMES = (
    1e308,
    -1e308,
    1.7976931348623157e308,
    1e300,
    1e200,
    1e160,
    1e30,
    -1e30,
    1e-300,
    1e-320,
    5e-324,
    0.0,
    -0.0,
    0,
    -1,
    -1e-9,
)


def extreme(data: dict, rng, ctx) -> _Mut:
    """A finite but extreme number: near overflow, subnormal, zero or negative."""
    path, _ = _pick(rng, _numbers(data))
    new = _pick(rng, EXTREMES)
    _put(data, path, new)
    return _Mut(f"{fmt(path)} = {show(new)}", (key_of(path),))


HUGE_INTS = (10**400, -(10**400), 10**309, 2**64, 2**63, -(2**63) - 1, 10**20)


def huge_int(data: dict, rng, ctx) -> _Mut:
    """A TOML integer too large for 64 bits, or for a float (``1`` and 400 zeros)."""
    path, _ = _pick(rng, _numbers(data))
    new = _pick(rng, HUGE_INTS)
    _put(data, path, new)
    expect = "reject" if abs(new) > 1.7976931348623157e308 else "either"
    return _Mut(f"{fmt(path)} = {show(new)}", (key_of(path),), expect)


def ragged_array(data: dict, rng, ctx) -> _Mut:
    """An array whose rows differ in length, mix numbers and rows, or are empty."""
    two = _arrays(data, ndim=2)
    one = [(p, v) for p, v in _arrays(data, ndim=1) if p != ("reference", "agents")]
    if two and (not one or rng.random() < 0.7):
        path, arr = _pick(rng, two)
        arr = copy.deepcopy(arr)
        i = int(rng.integers(len(arr)))
        op = _pick(rng, ["short-row", "long-row", "row-scalar", "empty-row", "empty", "nested"])
        if op == "short-row":
            arr[i] = arr[i][:-1]
        elif op == "long-row":
            arr[i] = [*arr[i], 0.0]
        elif op == "row-scalar":
            arr[i] = arr[i][0]
        elif op == "empty-row":
            arr[i] = []
        elif op == "empty":
            arr = []
        else:
            arr[i] = [[arr[i][0]], *arr[i][1:]]
        detail = f"{fmt(path)}: {op} (row {i})" if op != "empty" else f"{fmt(path)} = []"
    else:
        path, arr = _pick(rng, one)
        arr = copy.deepcopy(arr)
        op = _pick(rng, ["nested", "empty"])
        arr = [[arr[0], arr[0]], *arr[1:]] if op == "nested" else []
        detail = f"{fmt(path)}: {op}" if op == "nested" else f"{fmt(path)} = []"
    _put(data, path, arr)
    return _Mut(detail, (key_of(path),), "reject")


def deep_array(data: dict, rng, ctx) -> _Mut:
    """An array nested 3 to 100,000 deep where a number or an array goes."""
    pool = _arrays(data) + _numbers(data)
    path, _ = _pick(rng, pool)
    depth = int(_pick(rng, [3, 8, 64, 1000, 100_000]))
    new = Raw("[" * depth + "1.0" + "]" * depth, f"[[[...1.0...]]] ({depth} deep)")
    _put(data, path, new)
    return _Mut(f"{fmt(path)} = {new.label}", (key_of(path),), "reject")


def _swarm(data: dict, n: int, graph: str, dim: int) -> None:
    """Replace the agents by ``n`` agents in a box, on a named graph, in a grid formation."""
    half = 3.0 * n ** (1.0 / dim)
    data["agents"] = {
        "count": n,
        "dim": dim,
        "seed": 1,
        "positions": {"box": [[-half] * dim, [half] * dim]},
    }
    data["graph"] = {"kind": graph}
    data["formation"] = {"shape": "grid", "side": 3.0}
    data.pop("obstacles", None)  # a random start inside an obstacle would end it early
    data.pop("events", None)  # and so would two agents within the collision distance
    ref = data.get("reference")
    if ref is not None and isinstance(ref.get("agents"), list):
        ref["agents"] = [i for i in ref["agents"] if i < n]


def huge_size(data: dict, rng, ctx) -> _Mut:
    """Sizes that cannot finish in the budget: 10**7 agents, dt = 1e-9, t_final = 1e12."""
    dim = ctx.scenario.dim
    variant = _pick(
        rng,
        [
            "count-1e7",
            "count-1e5",
            "count-1e4",
            "count-2000-complete",
            "count-2000-complete-numpy",
            "dt-1e-9",
            "t_final-1e12",
            "tolerance-1e-15",
            "rk4-dt-1e-7",
            "max_steps-1e12",
        ],
    )
    keys: tuple[str, ...]
    time = data["time"]
    if variant.startswith("count-"):
        n = {"1e7": 10**7, "1e5": 10**5, "1e4": 10**4}.get(variant.split("-")[1], 2000)
        graph = "complete" if "complete" in variant else "ring"
        _swarm(data, n, graph, dim)
        keys = ("agents.count", "graph.kind")
        detail = f"agents.count = {n}, graph.kind = {graph!r}"
        if variant.endswith("numpy"):
            # scipy's solvers run on the numpy path only (every protocol is compiled)
            time["method"] = "scipy:RK45"
            keys += ("time.method",)
            detail += ", time.method = 'scipy:RK45' (numpy path)"
    elif variant == "dt-1e-9":
        time["dt"] = 1e-9
        keys, detail = ("time.dt",), "time.dt = 1e-9"
    elif variant == "t_final-1e12":
        time["t_final"] = 1e12
        keys, detail = ("time.t_final",), "time.t_final = 1e12"
    elif variant == "tolerance-1e-15":
        time["rtol"] = time["atol"] = 1e-15
        keys, detail = ("time.rtol", "time.atol"), "time.rtol = time.atol = 1e-15"
    elif variant == "rk4-dt-1e-7":
        time["method"], time["dt"] = "rk4", 1e-7
        keys, detail = ("time.dt", "time.method"), "time.method = 'rk4', time.dt = 1e-7"
    else:
        time["max_steps"] = 10**12
        keys, detail = ("time.max_steps",), "time.max_steps = 10**12"
    return _Mut(detail, keys)


#: Special paths: (how the file is put on disk, expected answer).
PATH_KINDS = {
    "fifo": "reject",
    "devzero": "reject",
    "directory": "reject",
    "missing": "reject",
    "symlink-loop": "reject",
    "empty": "reject",
    "non-utf8": "reject",
    "no-suffix": "either",
    "bare-name": "either",
    "bom": "either",
    "crlf": "either",
    "non-ascii-name": "either",
    "symlink": "either",
}


def special_path(data: dict, rng, ctx) -> _Mut:
    """A FIFO, a symlink to /dev/zero, a directory, no .toml suffix, a BOM, "café"..."""
    kind = _pick(rng, PATH_KINDS)
    text = dump(data)
    if kind == "empty":
        text = b""
    elif kind == "non-utf8":
        text = text.replace(b'name = "', 'name = "caf\xe9 '.encode("latin-1"), 1)
    elif kind == "bom":
        text = b"\xef\xbb\xbf" + text
    elif kind == "crlf":
        text = text.replace(b"\n", b"\r\n")
    return _Mut(f"path: {kind}", ("{file}",), PATH_KINDS[kind], kind, text)


def boundary(data: dict, rng, ctx) -> _Mut:
    """States on a boundary: an agent at r(1 + 1e-9) from an obstacle centre, 1e-12 apart."""
    sc = ctx.scenario
    x = np.array(sc.positions)
    n, dim = x.shape
    variant = _pick(
        rng,
        [
            "outside-surface-1e-9",
            "outside-surface-1e-9",
            "on-surface",
            "inside-1e-12",
            "on-detection-radius",
            "pair-1e-12",
            "pair-coincident",
        ],
    )
    i = int(rng.integers(n))
    keys: tuple[str, ...] = ("agents.positions",)
    expect = "either"
    if variant.startswith("pair"):
        j = (i + 1 + int(rng.integers(n - 1))) % n if n > 1 else i
        x[j] = x[i].copy()
        if variant == "pair-1e-12":
            x[j, 0] += 1e-12
        else:
            expect = "reject"
        detail = f"agents {i} and {j} {'1e-12 apart' if variant == 'pair-1e-12' else 'coincide'}"
    else:
        factor = {
            "outside-surface-1e-9": 1 + 1e-9,
            "on-surface": 1.0,
            "inside-1e-12": 1 - 1e-12,
            "on-detection-radius": None,
        }[variant]
        if not sc.obstacles:
            # No obstacle to sit on: add one just beyond agent i, away from the others.
            u = x[i] - x.mean(axis=0)
            u = u / np.linalg.norm(u) if np.linalg.norm(u) > 0 else np.eye(dim)[0]
            r, big_r = 0.5, 1.0
            s = big_r if factor is None else r * factor
            center = x[i] + s * u
            data["obstacles"] = [
                {"center": center.tolist(), "radius": r, "detection_radius": big_r}
            ]
            k = 0
        else:
            k = int(rng.integers(len(sc.obstacles)))
            ob = sc.obstacles[k]
            u = rng.standard_normal(dim)
            u /= np.linalg.norm(u)
            s = ob.detection_radius if factor is None else ob.radius * factor
            x[i] = np.asarray(ob.center) + s * u
        keys += (f"obstacles[{k}]",)
        if variant == "inside-1e-12":
            expect = "reject"
        detail = f"agent {i} {variant} of obstacles[{k}]"
    agents = data["agents"]
    agents["positions"] = x.tolist()
    agents.pop("dim", None)
    return _Mut(detail, keys, expect)


def remove_key(data: dict, rng, ctx) -> _Mut:
    """Remove a key or a whole section (required or not)."""
    pool = [
        p
        for p, _ in _walk(data)
        if p and len(p) <= 3 and (isinstance(p[-1], str) or p[0] == "obstacles")
    ]
    path = _pick(rng, pool)
    _drop(data, path)
    keys = (key_of(path),) + ((key_of(path[:-1]),) if len(path) > 1 else ())
    return _Mut(f"remove {fmt(path)}", keys)


_GENERIC_KEYS = ("colour", "solver", "units", "t_end", "comment", "café", "Name")


def _typo(key: str, rng) -> str:
    op = _pick(rng, ["swap", "double", "drop", "upper", "dash"])
    if len(key) < 2:
        return key + key
    i = int(rng.integers(len(key) - 1))
    if op == "swap":
        return key[:i] + key[i + 1] + key[i] + key[i + 2 :]
    if op == "double":
        return key[: i + 1] + key[i] + key[i + 1 :]
    if op == "drop":
        return key[:i] + key[i + 1 :]
    if op == "upper":
        return key.upper()
    return key.replace("_", "-") if "_" in key else key + "-"


def unknown_key(data: dict, rng, ctx) -> _Mut:
    """An unknown key in some table: a typo of a valid one, or a foreign name."""
    tables: list[tuple[Key, dict, set]] = [((), data, set(SCHEMA))]
    for sec, value in data.items():
        if isinstance(value, dict) and isinstance(SCHEMA.get(sec), dict):
            tables.append(((sec,), value, set(SCHEMA[sec])))
            for sub, gen in value.items():
                if isinstance(gen, dict) and sec == "agents":
                    tables.append(((sec, sub), gen, set(GENERATOR_KEYS)))
    for k, ob in enumerate(data.get("obstacles", [])):
        tables.append((("obstacles", k), ob, set(SCHEMA["obstacles"][0])))
    path, table, valid = _pick(rng, tables)
    for _ in range(20):
        if table and rng.random() < 0.7:
            new = _typo(str(_pick(rng, table)), rng)
        else:
            new = str(_pick(rng, _GENERIC_KEYS))
        if new not in valid and new not in table:
            break
    else:  # pragma: no cover - 20 valid typos in a row
        new = "zz_unknown"
    value = _pick(rng, [1.0, "x", True])
    table[new] = value
    return _Mut(f"add {fmt((*path, new))} = {show(value)}", (fmt((*path, new)),), "reject")


def generator(data: dict, rng, ctx) -> _Mut:
    """Start generators: ``{ around = "formation" }`` for velocities, odd boxes, empty tables."""
    sc = ctx.scenario
    n, dim = sc.n, sc.dim
    lo, hi = [-1.0] * dim, [1.0] * dim
    variants: dict[str, tuple[str, Any, str]] = {
        "velocities-around-formation": ("velocities", {"around": "formation"}, "either"),
        "velocities-around-noise": ("velocities", {"around": "formation", "noise": 0.5}, "either"),
        "velocities-box": ("velocities", {"box": [lo, hi]}, "either"),
        "positions-box-reversed": ("positions", {"box": [hi, lo]}, "reject"),
        "positions-empty-table": ("positions", {}, "reject"),
        "positions-around-circle": ("positions", {"around": "circle"}, "reject"),
        "positions-noise-only": ("positions", {"noise": 1.0}, "reject"),
        "positions-negative-noise": ("positions", {"around": "formation", "noise": -1.0}, "reject"),
        "positions-center-wrong-dim": (
            "positions",
            {"around": "formation", "center": [0.0] * (dim + 1)},
            "reject",
        ),
        "positions-box-and-around": (
            "positions",
            {"box": [lo, hi], "around": "formation"},
            "either",
        ),
        "positions-box-flat": ("positions", {"box": [0.0, 1.0]}, "reject"),
    }
    variant = _pick(rng, variants)
    which, spec, expect = variants[variant]
    agents = data["agents"]
    agents[which] = spec
    if which == "positions":
        agents["count"] = n  # a generated start needs the count
    return _Mut(f"agents.{which} = {show(spec)}", (f"agents.{which}", "agents.count"), expect)


#: The mutation kinds, by name.
KINDS: dict[str, Callable[[dict, np.random.Generator, _Ctx], _Mut]] = {
    "type-swap": type_swap,
    "non-finite": non_finite,
    "extreme": extreme,
    "huge-int": huge_int,
    "ragged-array": ragged_array,
    "deep-array": deep_array,
    "huge-size": huge_size,
    "special-path": special_path,
    "boundary": boundary,
    "remove-key": remove_key,
    "unknown-key": unknown_key,
    "generator": generator,
}


def build_case(
    seed: int, index: int, *, t_cap: float = T_CAP, kinds: tuple[str, ...] | None = None
) -> Case:
    """The ``index``-th case of the campaign seeded by ``seed``.

    Parameters
    ----------
    seed, index
        Non-negative integers; the case's generator is
        ``default_rng(SeedSequence(seed, spawn_key=(index,)))``.
    t_cap
        Cap on the built-in's ``time.t_final``, in s, applied before mutating.
    kinds
        The mutation kinds to draw from (default: all of :data:`KINDS`, in order).
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
    builtin = str(_pick(rng, builtin_names()))
    kind = str(_pick(rng, kinds or tuple(KINDS)))
    data = base_data(builtin, t_cap)
    mut = KINDS[kind](data, rng, _Ctx(builtin, data))
    content = mut.content if mut.content is not None else dump(data)
    return Case(
        seed, index, builtin, kind, mut.detail, content, mut.path_kind, mut.keys, mut.expect
    )


def build_cases(seed: int, count: int, **kw) -> list[Case]:
    """Cases ``0 .. count - 1`` of the campaign seeded by ``seed``."""
    return [build_case(seed, i, **kw) for i in range(count)]


def materialize(case: Case, folder: Path) -> tuple[str, Path, str]:
    """Put a case's file on disk under ``folder``.

    Returns
    -------
    arg, cwd, file
        The path to give the CLI, the directory to run it in, and the file's name
        (what ``"{file}"`` in :attr:`Case.keys` stands for).
    """
    import os

    folder.mkdir(parents=True, exist_ok=True)
    kind = case.path_kind
    name = {
        "no-suffix": "scenario",
        "bare-name": "myscenario",
        "non-ascii-name": "café-ü.toml",
    }.get(kind, "case.toml")
    path = folder / name
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "devzero":
        path.symlink_to("/dev/zero")
    elif kind == "directory":
        path.mkdir()
    elif kind == "missing":
        pass
    elif kind == "symlink-loop":
        path.symlink_to(folder / "loop.toml")
        (folder / "loop.toml").symlink_to(path)
    elif kind == "symlink":
        (folder / "real.toml").write_bytes(case.content)
        path.symlink_to(folder / "real.toml")
    else:
        path.write_bytes(case.content)
    arg = name if kind == "bare-name" else str(path)
    return arg, folder, name


def describe(case: Case) -> str:
    """The case's name and the first lines of its file (for a failure message)."""
    head = case.content[:400].decode("utf-8", "replace")
    head = re.sub(r"\n{2,}", "\n", head)
    return f"{case.name}\n--- file (first 400 bytes) ---\n{head}"

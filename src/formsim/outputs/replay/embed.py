"""What a replay page embeds: one run as compact arrays, thinned by a stated rule.

A :class:`RunView` is what the page needs of a run, from a :class:`~formsim.Result`
(:func:`view_of_result`) or from an output folder or ``trajectory.npz``
(:func:`view_of_folder`). :func:`payload` turns it into the page's JSON: scalars as
JSON numbers, arrays as base64 of little-endian Float32 (times as Float64, indices as
Int32), which the page decodes with ``atob`` into typed arrays.

The thinning rule (docs/outputs.md, "The replay page")
------------------------------------------------------
A frame holds, per agent, the position, the velocity and the input (float32): the
input by term for up to :data:`TERMS_MAX_AGENTS` agents (their sum is the nominal
input; the applied one is stored too when a saturation or CBF filter changes it), else
the applied input alone. With ``B`` the bytes of one frame, the page keeps at most

    F = min(max(MIN_FRAMES, floor(FRAME_BYTES / B)), floor(MAX_FRAME_BYTES / B))

frames (at least 2; on a page of several runs, ``FRAME_BYTES`` is shared among them):
every k-th stored sample from the first, k the smallest stride
that keeps at most F - 1 of them, and always the last sample. The time series
(formation error, least clearance, V, the largest ‖u_i‖) are embedded at the same
frames; the obstacle term's switching on and off, a collision, the graph's changes and
the trapped episodes are marked at their exact times.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import FormsimError

__all__ = [
    "RunView",
    "view_of_result",
    "view_of_folder",
    "payload",
    "frame_indices",
    "FRAME_BYTES",
    "MAX_FRAME_BYTES",
    "MIN_FRAMES",
    "TERMS_MAX_AGENTS",
    "SHAPE_MAX_AGENTS",
    "GRAPH_MAX_EDGES",
]

#: The frames of a run take about this many bytes (before base64) when they can.
FRAME_BYTES = 1_200_000
#: ... and never more than this many, however many agents.
MAX_FRAME_BYTES = 10_000_000
#: Frames kept at least (within :data:`MAX_FRAME_BYTES`), so that a large run still plays.
MIN_FRAMES = 400
#: Up to this many agents each frame holds the input by term (hover shows it).
TERMS_MAX_AGENTS = 100
#: Up to this many agents the desired shape is drawn (fitted to the agents per frame).
SHAPE_MAX_AGENTS = 200
#: The graph layer holds at most this many directed edges over all its epochs, and the
#: formation layer at most this many pairs (so that a page of 100,000 agents stays near
#: 17 MB: 13.3 MB of frames in base64 and two layers of 2.1 MB at most).
GRAPH_MAX_EDGES = 200_000


@dataclass(frozen=True, eq=False)
class RunView:
    """One run as the replay page sees it.

    Attributes
    ----------
    name, label : str
        The scenario's name; the label the page shows (a protocol in a comparison).
    t : ndarray, shape (T,)
    x, v, u : ndarray, shape (T, n, d)
    u_terms : dict of str to ndarray, shape (T, n, d)
    filtered : bool
        Whether ``u`` differs from the sum of ``u_terms`` (saturation, CBF filter).
    lyapunov : ndarray, shape (T,)
    status, outcome, message : str
    scenario : Scenario or None
        None for a bare ``trajectory.npz``: no obstacles, graph or formation are drawn.
    event : dict or None
        ``kind``, ``t``, ``agents``, ``obstacle`` of the event that ended the run.
    trapped : list of (float, float)
    graph : list of (float, ndarray of shape (E, 2)) or None
        The graph's epochs: from each time on, its directed edges ``(i, j)``: i receives
        from j.
    metrics : dict
        A few of the run's metrics, shown in the page's header.
    formation_error, clearance, max_control : ndarray, shape (T,) or None
        The series, where already known (a Result's); else computed at the frames.
    inside_zone : ndarray of bool, shape (T,) or None
    """

    name: str
    label: str
    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    u: np.ndarray
    u_terms: dict
    filtered: bool
    lyapunov: np.ndarray | None
    status: str
    outcome: str
    message: str
    scenario: object = None
    event: dict | None = None
    trapped: list = field(default_factory=list)
    graph: list | None = None
    metrics: dict = field(default_factory=dict)
    formation_error: np.ndarray | None = None
    clearance: np.ndarray | None = None
    max_control: np.ndarray | None = None
    inside_zone: np.ndarray | None = None
    notes: tuple[str, ...] = ()


_HEADER_METRICS = (
    "convergence_time",
    "formation_error",
    "velocity_disagreement",
    "min_agent_distance",
    "control_effort",
    "max_control",
    "trapped_time",
)


def _header_metrics(m: dict) -> dict:
    out = {}
    for k in _HEADER_METRICS:
        v = m.get(k)
        if isinstance(v, int | float) and math.isfinite(v):
            out[k] = float(v)
        elif v is None and k in m:
            out[k] = None
    cl = m.get("min_obstacle_clearance")
    if isinstance(cl, list) and cl:
        known = [float(c) for c in cl if isinstance(c, int | float) and math.isfinite(c)]
        out["min_obstacle_clearance"] = min(known) if known else None
    return out


def _graph_epochs_fixed(sc) -> list:
    from ...model.world import graph_changes

    g = sc.graph
    if getattr(sc, "sparse", False):
        rows = np.repeat(np.arange(g.indptr.size - 1), np.diff(g.indptr))
        epochs = [(0.0, np.column_stack([rows, g.indices]))]
    else:
        epochs = [(0.0, np.argwhere(np.asarray(g.adjacency) > 0))]
        epochs += [(t, np.argwhere(a > 0)) for t, a in graph_changes(sc)]
    return epochs


def _graph_epochs_log(log) -> list:
    return [(float(t), np.argwhere(a > 0)) for t, a in zip(log.times, log.adjacency, strict=True)]


def view_of_result(result, label: str | None = None) -> RunView:
    """The :class:`RunView` of a :class:`~formsim.Result`."""
    from ..run_data import event_summary, filtered_input

    sc = result.scenario
    event = event_summary(result.event)
    s = result.series
    log = getattr(result, "world_log", None)
    graph = _graph_epochs_log(log) if log is not None else _graph_epochs_fixed(sc)
    clear = None
    if s is not None and s.clearance.shape[1]:
        clear = s.clearance.min(axis=1)
    return RunView(
        name=sc.name,
        label=label or sc.name,
        t=result.t,
        x=result.x,
        v=result.v,
        u=result.u,
        u_terms=dict(result.u_terms),
        filtered=filtered_input(result),
        lyapunov=result.lyapunov,
        status=result.status,
        outcome=result.outcome,
        message=result.message,
        scenario=sc,
        event=event,
        trapped=[tuple(map(float, p)) for p in result.metrics.get("trapped_intervals") or ()],
        graph=graph,
        metrics=_header_metrics(result.metrics),
        formation_error=None if s is None else s.formation_error,
        clearance=clear,
        max_control=None if s is None else s.max_control,
        inside_zone=None if s is None else s.inside_zone,
    )


def view_of_folder(path: str | Path, label: str | None = None) -> RunView:
    """The :class:`RunView` of an output folder of ``formsim run``, or of its
    ``trajectory.npz`` (with the ``scenario.toml`` and ``summary.json`` beside it,
    where they are).

    Raises
    ------
    FormsimError
        Naming ``PATH`` when it is neither, or the file is not a formsim trajectory.
    """
    p = Path(path)
    npz = p / "trajectory.npz" if p.is_dir() else p
    if not npz.is_file():
        where = "holds no trajectory.npz" if p.is_dir() else "is not a file or folder"
        raise FormsimError(
            "PATH",
            f"{str(path)!r} {where}; give an output folder of 'formsim run' or its trajectory.npz",
        )
    folder = npz.parent
    try:
        with np.load(npz, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError) as exc:
        raise FormsimError("PATH", f"{str(npz)!r} is not a readable .npz file ({exc})") from None
    missing = [k for k in ("t", "x", "v", "u") if k not in arrays]
    if missing:
        raise FormsimError(
            "PATH",
            f"{str(npz)!r} has no {', '.join(missing)}: it is not a formsim trajectory.npz",
        )
    t, x, v, u = (np.asarray(arrays[k], dtype=float) for k in ("t", "x", "v", "u"))
    if x.ndim != 3 or x.shape != v.shape or x.shape != u.shape or t.shape != x.shape[:1]:
        raise FormsimError(
            "PATH",
            f"{str(npz)!r} holds arrays of inconsistent shapes (t {t.shape}, x {x.shape}): "
            "not a formsim trajectory.npz",
        )
    if t.size == 0 or not all(np.isfinite(a).all() for a in (t, x, v, u)):
        raise FormsimError("PATH", f"{str(npz)!r} holds no samples, or non-finite ones")
    notes = []
    terms = {}
    for k in arrays:
        if k.startswith("u_") and k != "u_nominal":
            a = np.asarray(arrays[k])
            if a.shape == x.shape and a.dtype.kind == "f" and np.isfinite(a).all():
                terms[k[2:]] = a
            else:
                notes.append(f"{k} (not finite, or not of the trajectory's shape)")
    u_nom = arrays.get("u_nominal")
    lyap = arrays.get("lyapunov")
    if lyap is not None:
        lyap = np.asarray(lyap, dtype=float) if np.shape(lyap) == t.shape else None
        if lyap is None or not np.isfinite(lyap).all():
            notes.append("V (not finite, or not one value per sample)")
            lyap = None
    sc = None
    toml = folder / "scenario.toml"
    if toml.is_file():
        from ...scenario import load_scenario

        sc = load_scenario(toml)
        if (sc.n, sc.dim) != x.shape[1:]:
            raise FormsimError(
                "PATH",
                f"{str(toml)!r} is for {sc.n} agents in {sc.dim}-D but the trajectory has "
                f"{x.shape[1]} in {x.shape[2]}-D: they are not of one run",
            )
    else:
        notes.append("no scenario.toml beside the trajectory: obstacles, graph and formation")
    summary = {}
    js = folder / "summary.json"
    if js.is_file():
        try:
            summary = json.loads(js.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            summary = None
        if not isinstance(summary, dict):
            notes.append("summary.json (unreadable): status, events and metrics")
            summary = {}
    m = summary.get("metrics") if isinstance(summary.get("metrics"), dict) else {}
    event = _event_of(summary.get("event"))
    if summary.get("event") is not None and event is None:
        notes.append("summary.json's event (malformed)")
    trapped = []
    pairs = m.get("trapped_intervals") or []
    try:
        trapped = [tuple(float(v) for v in pair) for pair in pairs]
        if not all(len(p) == 2 and all(map(math.isfinite, p)) for p in trapped):
            raise ValueError(pairs)
    except (TypeError, ValueError):
        notes.append("summary.json's trapped_intervals (malformed)")
        trapped = []
    graph = None
    if sc is not None:
        graph = _graph_epochs_fixed(sc)
        if getattr(sc.world, "proximity", None) is not None:
            graph = _proximity_epochs(sc, x[0], folder / "graph.csv", notes)
    name = sc.name if sc is not None else summary.get("scenario", npz.stem)
    return RunView(
        name=name,
        label=label or name,
        t=t,
        x=x,
        v=v,
        u=u,
        u_terms=terms,
        filtered=u_nom is not None,
        lyapunov=lyap,
        status=str(summary.get("status", "unknown")),
        outcome=str(summary.get("outcome", "unknown")),
        message=str(summary.get("message", "")),
        scenario=sc,
        event=event,
        trapped=trapped,
        graph=graph,
        metrics=_header_metrics(m),
        notes=tuple(notes),
    )


def _event_of(ev) -> dict | None:
    """``summary.json``'s ``event`` as the page reads it, or None where it is malformed."""
    if not isinstance(ev, dict):
        return None
    try:
        t = float(ev["t"])
        agents = [int(a) for a in ev.get("agents") or ()]
    except (KeyError, TypeError, ValueError):
        return None
    if not (np.isfinite(t) and isinstance(ev.get("kind"), str)):
        return None
    return {"kind": ev["kind"], "t": t, "agents": agents, "obstacle": ev.get("obstacle")}


def _proximity_epochs(sc, x0, csv: Path, notes: list) -> list:
    """A proximity graph's epochs from ``graph.csv``'s link changes, from the links at the
    start (:func:`formsim.model.world.proximity_adjacency`)."""
    from ...model.world import proximity_adjacency

    a = proximity_adjacency(x0, sc.world.proximity) > 0
    epochs = [(0.0, np.argwhere(a))]
    if not csv.is_file():
        notes.append("no graph.csv beside the trajectory: the proximity graph at the start only")
        return epochs
    rows = csv.read_text(encoding="utf-8", errors="replace").splitlines()[1:]
    current = None
    n = a.shape[0]
    for row in rows:
        try:
            t, change, i, j, _ = row.split(",")
            if change not in ("on", "off"):
                continue
            i, j, t = int(i), int(j), float(t)
            if not (0 <= i < n and 0 <= j < n and math.isfinite(t)):
                raise ValueError(row)
        except ValueError:
            notes.append("graph.csv's link changes after a malformed row")
            break
        if current is not None and t != current:
            epochs.append((current, np.argwhere(a)))
        a[i, j] = a[j, i] = change == "on"
        current = t
    if current is not None:
        epochs.append((current, np.argwhere(a)))
    return epochs


def frame_indices(T: int, frame_bytes: int, share: int = 1) -> np.ndarray:
    """The stored samples the page keeps as frames, by the rule of this module's doc;
    on a page of ``share`` runs (compare.html), each gets ``FRAME_BYTES / share``."""
    cap = max(MIN_FRAMES, FRAME_BYTES // max(share, 1) // max(frame_bytes, 1))
    cap = max(2, min(cap, MAX_FRAME_BYTES // max(frame_bytes, 1)))
    if T <= cap:
        return np.arange(T)
    k = math.ceil((T - 1) / (cap - 1))
    idx = np.arange(0, T, k)
    if idx[-1] != T - 1:
        idx = np.append(idx, T - 1)
    return idx


def _b64(a, dtype="<f4") -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _planar_outline(ob, dims, radius: float) -> list:
    from ..geometry import shape_outline

    return np.round(shape_outline(ob, np.zeros(2), dims, radius), 6).tolist()


def _obstacles(sc, t: np.ndarray) -> list:
    out = []
    for ob in sc.obstacles:
        d = ob.center.size
        item = {"r": float(ob.radius), "R": float(ob.detection_radius)}
        if ob.moving:
            item["track"] = _b64(ob.center_at(t).reshape(t.size, d))
        else:
            item["center"] = [float(c) for c in ob.center]
        if ob.shape is not None:
            if d == 2:
                item["outline"] = [
                    _planar_outline(ob, (0, 1), float(ob.radius)),
                    _planar_outline(ob, (0, 1), float(ob.detection_radius)),
                ]
            else:
                item["vertices"] = np.round(ob.shape.vertices, 6).tolist()
        out.append(item)
    return out


def _formation(sc, x: np.ndarray) -> dict | None:
    """The formation's edges and, for few agents, the desired shape fitted to the agents
    at each frame: ``p_i = R q_i + c`` with ``q`` the centred realisation. None past
    :data:`GRAPH_MAX_EDGES` edges."""
    from ..geometry import fit_rotation, formation_edges

    n = x.shape[1]
    if getattr(sc, "sparse", False) or sc.pairs == "graph" and n > SHAPE_MAX_AGENTS:
        edges = _graph_epochs_fixed(sc)[0][1]
        edges = edges[edges[:, 0] < edges[:, 1]]  # each pair once
    else:
        edges = formation_edges(sc.formation.distances)
    if len(edges) > GRAPH_MAX_EDGES:
        return None
    out = {"edges": _b64(edges, "<i4"), "shape": None}
    if n <= SHAPE_MAX_AGENTS and not getattr(sc, "sparse", False):
        q = sc.formation.points - sc.formation.points.mean(axis=0)
        rot, c = fit_rotation(q, x)
        out["shape"] = {"points": _b64(q), "R": _b64(rot), "c": _b64(c)}
    return out


def _graph(epochs: list, frames_t: np.ndarray) -> dict | None:
    total = sum(len(e) for _, e in epochs)
    note = None
    if total > GRAPH_MAX_EDGES:
        # keep the epochs in force at the frames (the page draws only those)
        at = np.searchsorted([t for t, _ in epochs], frames_t, side="right") - 1
        k = np.unique(np.maximum(at, 0))
        epochs = [epochs[i] for i in k]
        total = sum(len(e) for _, e in epochs)
        note = "the graph's changes between frames"
        if total > GRAPH_MAX_EDGES:
            note = f"the graph's edges (more than {GRAPH_MAX_EDGES:,})"
            return {"times": [], "edges": [], "offsets": [], "note": note}
    offsets = np.cumsum([0] + [len(e) for _, e in epochs])
    flat = np.concatenate([np.asarray(e, dtype=np.int64).reshape(-1, 2) for _, e in epochs])
    return {
        "times": [float(t) for t, _ in epochs],
        "offsets": offsets.tolist(),
        "edges": _b64(flat, "<i4"),
        "note": note,
    }


def _edges_of_zone(t: np.ndarray, inside: np.ndarray) -> list:
    """The obstacle term switching on (``inside`` rising) and off, at sample times."""
    marks = []
    flips = np.flatnonzero(np.diff(inside.astype(np.int8)))
    for k in flips:
        on = bool(inside[k + 1])
        marks.append({"t": float(t[k + 1]), "kind": "zone-on" if on else "zone-off"})
    return marks


def _series_at(view: RunView, idx: np.ndarray) -> dict:
    """Formation error (m), least clearance (m), V (m²/s²) and max ‖u_i‖ (m/s²) at the
    frames, and the sample-resolution ``inside_zone`` flags."""
    from ...metrics import formation_error_series, max_norm_series

    sc = view.scenario
    x = view.x[idx]
    fe = view.formation_error
    if fe is not None:
        fe = fe[idx]
    elif sc is not None:
        if getattr(sc, "sparse", False):
            g, f = sc.graph, sc.formation
            rows = np.repeat(np.arange(g.indptr.size - 1), np.diff(g.indptr))
            dist = np.linalg.norm(x[:, rows] - x[:, g.indices], axis=-1)
            fe = np.abs(dist - f.edge_distances).max(axis=1)
        else:
            fe = formation_error_series(x, sc.formation.distances)
    clear, inside = view.clearance, view.inside_zone
    if sc is not None and sc.obstacles and (clear is None or inside is None):
        m = len(sc.obstacles)
        clear = np.full(view.t.size, np.inf)
        inside = np.zeros(view.t.size, dtype=bool)
        for k in range(m):
            ob = sc.obstacles[k]
            c = ob.clearance(view.x, view.t) if ob.moving else ob.clearance(view.x)
            clear = np.minimum(clear, c.min(axis=1))
            inside |= (c + ob.radius <= ob.detection_radius).any(axis=1)
    mc = view.max_control
    mc = mc[idx] if mc is not None else max_norm_series(view.u[idx])
    out = {"formation_error": fe, "max_control": mc}
    out["clearance"] = None if clear is None or not sc.obstacles else clear[idx]
    out["lyapunov"] = None if view.lyapunov is None else view.lyapunov[idx]
    return out, inside


def payload(view: RunView, share: int = 1) -> dict:
    """The page's JSON of one run (see the module's doc for the thinning rule), one of
    ``share`` runs on its page."""
    T, n, d = view.x.shape
    terms = list(view.u_terms) if n <= TERMS_MAX_AGENTS else []
    per_agent = 2 + len(terms) + (1 if view.filtered or not terms else 0)
    idx = frame_indices(T, per_agent * n * d * 4, share)
    t = view.t[idx]
    series, inside = _series_at(view, idx)
    events = []
    if inside is not None:
        events += _edges_of_zone(view.t, inside)
    if view.event:
        events.append({"t": float(view.event["t"]), "kind": view.event["kind"]})
    if view.graph and len(view.graph) > 1:
        events += [{"t": float(t0), "kind": "graph"} for t0, _ in view.graph[1:]]
    events.sort(key=lambda e: e["t"])
    sc = view.scenario
    formation = None if sc is None else _formation(sc, view.x[idx])
    graph = None if view.graph is None else _graph(view.graph, t)
    notes = list(view.notes)  # each a thing the page does not show
    if sc is not None and formation is None:
        notes.append(f"the formation's pairs (more than {GRAPH_MAX_EDGES:,})")
    if graph is not None and graph["note"]:
        notes.append(graph["note"])
    data = {
        "name": view.name,
        "label": view.label,
        "n": n,
        "dim": d,
        "samples": T,
        "frames": int(idx.size),
        "stride": int(idx[1] - idx[0]) if idx.size > 1 else 1,
        "t": _b64(t, "<f8"),
        "t_end": float(max(view.t[-1], view.event["t"] if view.event else view.t[-1])),
        "x": _b64(view.x[idx]),
        "v": _b64(view.v[idx]),
        "u": _b64(view.u[idx]) if view.filtered or not terms else None,
        "terms": {k: _b64(view.u_terms[k][idx]) for k in terms},
        "status": view.status,
        "outcome": view.outcome,
        "message": view.message,
        "event": view.event,
        "events": events,
        "trapped": [list(p) for p in view.trapped],
        "metrics": view.metrics,
        "series": {k: None if a is None else _b64(a) for k, a in series.items()},
        "obstacles": [] if sc is None else _obstacles(sc, t),
        "graph": graph,
        "formation": formation,
        "protocol": None if sc is None else sc.protocol.name,
        "description": "" if sc is None else sc.description.split(". ")[0],
        "collision_distance": 0.0 if sc is None else float(sc.collision_distance),
        "notes": notes,
    }
    return data

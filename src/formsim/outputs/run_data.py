"""What several writers read of a run alike (summary.json, trajectory.npz, the replay
page). Imports numpy only, so that every writer may import it."""

from __future__ import annotations

import numpy as np

__all__ = ["event_summary", "filtered_input"]


def event_summary(ev) -> dict | None:
    """``summary.json``'s ``event``: ``kind``, ``t``, ``agents``, ``obstacle`` of the
    :class:`~formsim.results.EventInfo` that ended the run, or None."""
    if ev is None:
        return None
    return {"kind": ev.kind, "t": ev.t, "agents": list(ev.agents), "obstacle": ev.obstacle}


def filtered_input(result) -> bool:
    """Whether a saturation or CBF filter made the applied input ``u`` differ from the
    protocol's ``u_nominal`` (then both are written, and the replay embeds both)."""
    return (
        result.u_nominal is not None
        and result.u_nominal is not result.u
        and not np.array_equal(result.u_nominal, result.u)
    )

"""How a run can end: each outcome's status name and message template, in one table.

Like diffrax's ``_solution.py`` ``RESULTS``: every way an integration ends is one member
of :class:`Outcome`, with the :attr:`Solution.status <formsim.integrate.Solution>` it
reports (``"ok"``, ``"event"`` or ``"failed"``) and the template of its message. The numpy
driver (:mod:`formsim.integrate.driver`, :mod:`formsim.integrate.rk`), the compiled dense
backend (:mod:`formsim.backends.dense`) and the sparse backend
(:mod:`formsim.backends.sparse`) all word their messages from here, so a compiled run's
message is the reference's, character for character.

The two collision events are worded by :meth:`formsim.dynamics.ClosedLoop.events` on the
numpy path; :data:`Outcome.EVENT_OBSTACLE` and :data:`Outcome.EVENT_AGENTS` hold the same
text, and ``tests/test_backend_dense.py`` pins the two together.
"""

from __future__ import annotations

import enum

__all__ = ["Outcome", "CHORD_NOTE", "RESULT_STATUS"]

#: Appended to an event's message when it was located on the chord of a failed fixed step.
CHORD_NOTE = " (located on a chord of a failed step)"

#: A solver status as a run's status (:attr:`formsim.Result.status`).
RESULT_STATUS = {"ok": "ok", "event": "collision", "failed": "diverged"}


class Outcome(enum.Enum):
    """One way a run ends: ``(status, template)``; :meth:`message` fills the template.

    The template's fields, by outcome: ``t`` (s) for a time; ``t0``, ``t1`` for a step's
    (or a stretch of steps') ends; ``agent``, ``obstacle``, ``i``, ``j`` for indices;
    ``radius``, ``distance`` (m); ``min_step`` (s) for a step size; ``max_steps``;
    ``reason`` for words (scipy's, or the quantity that is not finite).

    Step-size collapse ends an adaptive run (:func:`formsim.integrate.solve` and the
    compiled twin) in one of two ways. :data:`STEP_UNDERFLOW`: a trial step below ten
    float spacings of the run's largest time, ``10 spacing(max(|t|, |t_end|))``: scipy's
    rule ("required step size is less than spacing between numbers"), measured at the
    end time so that it does not depend on where the time axis starts (near ``t = 0``
    scipy's floor is near 0 too, and a run can creep at steps of 1e-33 s).
    :data:`STEP_STALLED`: over a window of ``STALL_WINDOW`` accepted steps
    (:mod:`formsim.integrate.driver`), the pace would need more steps to reach the end
    than ``max_steps`` leaves.
    """

    # -- every solver (Solution.status, Solution.message) -------------------------
    OK = ("ok", "")
    EVENT_OBSTACLE = (
        "event",
        "collision at t={t:.6f} s: agent {agent} reached the surface of "
        "obstacles[{obstacle}] (distance to centre = radius {radius:g} m)",
    )
    EVENT_AGENTS = (
        "event",
        "collision at t={t:.6f} s: agents {i} and {j} came within "
        "collision_distance {distance:g} m",
    )
    EVENT_COINCIDE = (
        "event",
        "collision at t={t:.6f} s: agents {i} and {j} coincide (distance 0)",
    )
    FIXED_STEP_NONFINITE = (
        "failed",
        "non-finite state in the fixed step from t={t0:.6g} to t={t1:.6g}",
    )
    STEP_UNDERFLOW = ("failed", "step size fell below {min_step:.3g} s at t={t:.9g}")
    MAX_STEPS = ("failed", "gave up after {max_steps} steps at t={t:.6g} s")
    STEP_STALLED = (
        "failed",
        "step size collapsed: from t={t0:.9g} s to t={t1:.9g} s the steps averaged "
        "{min_step:.3g} s, a pace that cannot reach the end within max_steps = {max_steps}",
    )
    STEP_NONFINITE = ("failed", "non-finite state in the step from t={t:.9g} s")
    ENDED_EARLY = ("failed", "integration ended before the last output time")
    INITIAL_NONFINITE = ("failed", "non-finite right-hand side at the initial state (t={t:g} s)")
    HISTORY_OVERFLOW = (
        "failed",
        "the delay history ({capacity:.0f} steps) ran out at t={t:.6g} s: the steps within "
        "the longest network.delay outnumber it; loosen time.rtol or shorten network.delay",
    )
    GRAPH_LOG_FULL = (
        "failed",
        "the graph changed more than {capacity:.0f} times by t={t:.6g} s (links chattering "
        "at graph.range?): widen graph.hysteresis or shorten time.t_final",
    )
    SAMPLE_NONFINITE = ("failed", "non-finite interpolated state")
    SCIPY_FAILED = ("failed", "scipy solver failed at t={t:.9g} s: {reason}")
    # -- formsim.simulate, packaging the stored samples ---------------------------
    QUANTITY_OVERFLOW = ("failed", "{reason} is not finite (overflow) at the sample t={t:.6g} s")
    # -- the sparse path (fixed-step RK4, contacts checked at step ends) ---------
    REACHED_T_FINAL = ("ok", "reached t_final")
    STEP_END_OBSTACLE = (
        "event",
        "collision at t={t:.6f} s (a step end): agent {agent} is inside obstacle {obstacle} "
        "(distance to centre {distance:.6g} <= radius {radius:g})",
    )
    STEP_DIVERGED = (
        "failed",
        "diverged in the step from t={t0:.6f} s to t={t1:.6f} s: non-finite state "
        "of agent {agent} (a stage may have met a singularity: coincident neighbours "
        "or an obstacle surface)",
    )

    def __init__(self, status: str, template: str):
        self.status = status
        self.template = template

    @property
    def result_status(self) -> str:
        """The status of a run that ends this way: ``"ok"``, ``"collision"`` or ``"diverged"``."""
        return RESULT_STATUS[self.status]

    def message(self, **fields) -> str:
        """The message with ``fields`` filled in (unused ones are ignored)."""
        return self.template.format(**fields)

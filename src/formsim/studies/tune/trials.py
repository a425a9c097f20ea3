"""What every tuning method shares, whichever proposes the trials (Optuna's samplers in
:mod:`.run`, the gradient descents of :mod:`.gradient`): a trial's stored fields, the
progress bar, and the signal that stops a study after its running trial."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

from .objective import Evaluation
from .problem import TuneProblem

__all__ = ["trial_fields", "progress_bar", "stop_on"]


def trial_fields(problem: TuneProblem, ev: Evaluation) -> tuple[dict, dict[str, float]]:
    """What every trial of a study stores besides its value and parameters, whichever
    method proposed it: the user attributes (``"formsim"``: :meth:`Evaluation.attrs`)
    and the named constraints, in the order of :attr:`TuneProblem.constraint_names`."""
    cons = dict(zip(problem.constraint_names, ev.constraints, strict=True))
    return {"formsim": ev.attrs()}, cons


def progress_bar(total: int, enabled: bool):
    """The tuner's progress bar over ``total`` trials (off unless ``enabled``)."""
    from tqdm import tqdm

    return tqdm(
        total=total, desc="tuning", unit="trial", disable=not enabled, leave=False, delay=0.5
    )


@contextmanager
def stop_on(signum: int, study=None, first_only: bool = True):
    """While the block runs, signal ``signum`` stops ``study`` (if given) after its
    running trial; the yielded list records the signal for a loop that checks it.

    A second ``signum`` raises KeyboardInterrupt at once (``first_only``). Not installed
    off the main thread, where Python cannot take signals.
    """
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def handler(sig, frame):
        if got and first_only:
            raise KeyboardInterrupt
        got.append(sig)
        if study is not None:
            study.stop()

    old = signal.signal(signum, handler)
    try:
        yield got
    finally:
        signal.signal(signum, old)

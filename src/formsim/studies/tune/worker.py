"""One worker process of ``formsim tune --workers K``.

``python -m formsim.studies.tune.worker PAYLOAD`` loads the pickled arguments of
:func:`formsim.studies.tune.run._optimize` and runs its share of the trials against the
shared storage. The parent forwards a Ctrl-C as SIGUSR1, once, which stops the worker after its
running trial; the terminal's own SIGINT to the process group is ignored, so that a
worker does not see two.
"""

from __future__ import annotations

import pickle
import signal
import sys
from pathlib import Path


def main(path: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A stop that arrives while this process is still starting (before _optimize takes
    # SIGUSR1 over) is remembered here rather than killing the process.
    early: list[int] = []
    signal.signal(signal.SIGUSR1, lambda sig, frame: early.append(sig))
    args = pickle.loads(Path(path).read_bytes())
    from .run import _optimize

    if early:
        return

    def check(study, trial) -> None:
        if early:
            study.stop()

    _optimize(*args, callbacks=[check], stop_signal=signal.SIGUSR1)


if __name__ == "__main__":
    main(sys.argv[1])

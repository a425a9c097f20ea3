"""Tuning throughput: trials per second with one and several worker processes.

    python benchmarks/bench_tune.py                    # 200 trials per configuration
    python benchmarks/bench_tune.py --trials 100 --workers 1,2,4 --samples 8

Each configuration tunes ``protocol.a`` and ``protocol.beta`` of paper-a (TPE, the
default objective) into a fresh SQLite study in a temporary directory, the default
storage, and reports trials per second over the whole ``tune`` call (worker start-up
included). A short warm-up study first loads the numba kernels from the cache.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from formsim.tune import tune

PARAMS = ["protocol.a=log:0.01:30", "protocol.beta=log:0.1:100"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--samples", type=int, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tune("paper-a", PARAMS, trials=2, out=Path(tmp) / "warm", plots=False)
        base = None
        for w in (int(x) for x in args.workers.split(",")):
            t0 = time.perf_counter()
            res = tune(
                "paper-a",
                PARAMS,
                trials=args.trials,
                samples=args.samples,
                workers=w,
                out=Path(tmp) / f"w{w}",
                plots=False,
            )
            wall = time.perf_counter() - t0
            done = sum(r.state == "COMPLETE" for r in res.records)
            rate = done / wall
            base = base or rate
            print(
                f"workers {w}: {done} trials in {wall:.1f} s = {rate:.1f} trials/s "
                f"({rate / base:.2f}x)"
            )


if __name__ == "__main__":
    main()

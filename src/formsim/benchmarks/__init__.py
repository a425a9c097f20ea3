"""Benchmarks behind ``formsim bench``: what users call, end to end, beside the kernel alone.

Cases (:mod:`.suite`): ``paper_b`` one ``simulate()`` at matched accuracy against scipy
baselines; ``pairs`` all pairs at N = 1,024 through ``simulate()`` and the compiled
right-hand side against a bare pair kernel; ``batch`` 10,000 small runs through
``simulate_batch``; ``rivals`` each protocol on ``saturated-crossing``, compiled vs numpy,
and ``formsim compare``; ``swarm`` ``formsim run swarm-100k`` and the sparse stepper; and
``cold_start`` the first run in an empty numba cache. Each reports its targets; the Dask
sweep's scaling is ``benchmarks/bench_sweep.py``. Timings are medians of repeats on this
machine; never in tests.
"""

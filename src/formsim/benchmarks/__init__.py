"""Benchmarks behind ``formsim bench``: each case measures in one run and reports ratios.

Cases: (a) ``paper_b`` one run at matched accuracy against two scipy baselines; (b)
``pairs`` all-pairs scaling against a bare compiled pair kernel; (c) ``batch`` 10,000
small runs; (d) ``sparse`` a sparse swarm of up to 100,000 agents; and ``sweep`` the
Dask sweep's scaling. Timings are medians of repeats on this machine; never in tests.
"""

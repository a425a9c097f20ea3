"""Benchmark (d), the sparse swarm: see :mod:`formsim.benchmarks.sparse_case`."""

from formsim.benchmarks.sparse_case import main

if __name__ == "__main__":
    main()

"""A seeded fuzzer for scenario files (formsim issue 12, "Hardening").

``mutations``: named, reproducible mutations of the built-in scenarios, one case per
``(seed, index)``. ``contract``: runs ``formsim validate`` and ``formsim run`` on a case
in subprocesses, under a time and memory budget, and judges the answer. ``campaign``:
the long run (``python -m tests.fuzz.campaign --help``). ``test_fuzz_quick``: the CI slice.
See docs/hardening.md.
"""

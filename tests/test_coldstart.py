"""A first run says it compiles (backends/notice.py); compiled runs report progress as they go."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import formsim as fs
from formsim import load_scenario
from formsim.backends import notice as _notice

# A cached and an uncached numba function in a module file of their own (numba caches
# only functions defined in files).
KERNELS = """
from numba import njit

@njit(cache=True)
def cached(x):
    return x + 1

@njit
def uncached(x):
    return x - 1
"""


def _python(tmp_path, code: str, cache_dir) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path]),
        "NUMBA_CACHE_DIR": str(cache_dir),
    }
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        check=True,
    )


def test_the_notice_is_said_once_when_a_cached_kernel_compiles_and_not_when_it_loads(tmp_path):
    (tmp_path / "kernels_cs.py").write_text(KERNELS)
    code = """
        import kernels_cs as k
        from formsim.backends.notice import compile_notice
        with compile_notice(print):
            k.uncached(1)  # compiles in every process: not announced
            k.cached(1)
            k.cached(2.0)  # a second compilation: still one line
        k.cached(3j)  # compiled after the notice's scope: nothing said
        print("done")
    """
    first = _python(tmp_path, code, tmp_path / "numba-cache")
    assert first.stdout.splitlines() == [_notice.MESSAGE, "done"]
    second = _python(tmp_path, code, tmp_path / "numba-cache")  # loads from the cache
    assert second.stdout.splitlines() == ["done"]


def test_a_first_compiled_run_says_so_and_a_second_does_not(tmp_path):
    # The real kernels (the right-hand side of paper-b), in an empty numba cache.
    code = """
        import warnings
        import numpy as np
        import formsim as fs
        from formsim.backends import dense
        from formsim.backends.notice import compile_notice

        sc = fs.load_scenario("paper-b")
        p = dense.params_from_scenario(sc)
        y = np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            with compile_notice():
                dense.rhs(y, p)
        print([(w.category.__name__, str(w.message)) for w in seen])
    """
    first = _python(tmp_path, code, tmp_path / "numba-cache")
    assert first.stdout.strip() == str([("CompileNotice", _notice.MESSAGE)])
    second = _python(tmp_path, code, tmp_path / "numba-cache")
    assert second.stdout.strip() == "[]"


def test_the_cli_says_it_on_stderr_in_one_line(tmp_path):
    (tmp_path / "kernels_cs.py").write_text(KERNELS)
    code = """
        import kernels_cs as k
        from formsim.cli import root
        root._main = lambda argv: k.cached(1)  # a command whose first run compiles
        root.main([])
    """
    first = _python(tmp_path, code, tmp_path / "numba-cache")
    assert first.stderr.splitlines() == [_notice.MESSAGE] and first.stdout == ""
    assert _python(tmp_path, code, tmp_path / "numba-cache").stderr == ""


def test_the_notice_names_the_compile_once():
    assert _notice.MESSAGE.startswith("formsim: compiling the numba kernels once (about ")
    assert "later runs load them from the cache" in _notice.MESSAGE


# -- progress as it goes -----------------------------------------------------------


LONG = {"time.dt": 100.0}  # paper-a: 1e6 s of dopri5 take about a minute here


def test_a_compiled_run_reports_progress_before_its_end():
    # about 5 s of wall time here: progress is reported from the first second on
    sc = load_scenario("paper-a", overrides={**LONG, "time.t_final": 3e5})
    fs.simulate(sc, backend="numba", t_final=1.0, dt=0.1)  # compiled or loaded
    seen = []
    fs.simulate(sc, backend="numba", progress=seen.append)
    assert seen[-1] == 3e5 and len(seen) >= 3, seen
    assert seen[0] < 3e5  # reported before the end
    assert all(b > a for a, b in zip(seen, seen[1:], strict=False))

"""A quick seeded slice of the fuzz campaign (formsim issue 12), for CI.

Cases ``(seed 0, index 0..35)`` of :mod:`tests.fuzz.mutations`, capped at
``t_final <= 0.5`` s. Every case is checked against ``formsim validate``; every fourth
(``index % 4 == 0``) also against ``formsim run`` and the whole contract of
:mod:`tests.fuzz.contract`. The slice runs two cases at a time, once per module.

Cases seen failing at the time of writing are marked ``xfail(strict=False)``, grouped by
cause in :data:`KNOWN`; when a cause is fixed, its cases pass (XPASS) and its entry is to
be deleted. The long campaign is ``python -m tests.fuzz.campaign`` (docs/hardening.md).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest

from .campaign import warm_up
from .contract import Budget, check
from .mutations import build_case

SEED = 0
COUNT = 36
T_CAP = 0.5
BUDGET = Budget(validate_s=10.0, run_s=20.0, memory_mb=4096)

#: Built-ins that run kernels of their own, warmed up with paper-b's.
WORLD_BUILTINS = ("moving-crossing", "proximity-flock", "switching-union", "octahedron-delay")

#: Cause -> indices of the cases it fails (seen failing; remove an entry once fixed).
KNOWN: dict[str, tuple[int, ...]] = {}


def _runs(index: int) -> bool:
    return index % 4 == 0


CASES = [build_case(SEED, i, t_cap=T_CAP) for i in range(COUNT)]
_CAUSE = {i: cause for cause, indices in KNOWN.items() for i in indices}


def _param(case):
    marks = ()
    if case.index in _CAUSE:
        marks = (pytest.mark.xfail(strict=False, reason=_CAUSE[case.index]),)
    mode = "run" if _runs(case.index) else "validate"
    return pytest.param(case, id=f"{case.index}-{mode}-{case.builtin}-{case.kind}", marks=marks)


@pytest.fixture(scope="module")
def verdicts(tmp_path_factory):
    """Every case's verdict, computed two at a time after loading the kernels once."""
    root = tmp_path_factory.mktemp("fuzz")
    # the changing world's built-ins compile kernels of their own (a NetState, moving
    # obstacles' parameters): loaded here too, outside every case's budget
    warm_up(root / "warm", T_CAP, names=("paper-b", *WORLD_BUILTINS))

    def one(case):
        return check(case, root / f"case-{case.index}", BUDGET, run=_runs(case.index))

    with ThreadPoolExecutor(max_workers=2) as pool:
        return {v.case.index: v for v in pool.map(one, CASES)}


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_fuzz_case_meets_the_contract(case, verdicts):
    verdict = verdicts[case.index]
    if not verdict.ok:
        pytest.fail(verdict.explain(), pytrace=False)


def test_cases_are_reproducible_from_seed_and_index():
    again = build_case(SEED, 7, t_cap=T_CAP)
    assert again == CASES[7]
    assert build_case(SEED + 1, 7, t_cap=T_CAP).name != CASES[7].name


def test_known_failures_name_each_case_of_the_slice_once():
    indices = [i for group in KNOWN.values() for i in group]
    assert len(indices) == len(set(indices))
    assert all(0 <= i < COUNT for i in indices)

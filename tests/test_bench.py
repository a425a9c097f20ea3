"""`formsim bench --quick` runs in CI: every case measures and its answers match.

Timings are reported, never asserted (shared machines are noisy).
"""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_quick_runs_and_answers_match(tmp_path):
    out = tmp_path / "bench.json"
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "bench", "--quick", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(out.read_text())
    assert set(data["cases"]) == {"paper_b", "pairs", "batch", "sparse"}
    for name, case in data["cases"].items():
        assert case["answers_match"] is True, name
    a = data["cases"]["paper_b"]
    assert a["error"]["formsim"] <= 1e-6 and a["error"]["scipy_vectorised"] <= 1e-6
    assert a["speedup"]["vs_loop"] > 0 and a["seconds"]["formsim"] > 0
    rows = data["cases"]["pairs"]["rows"]
    assert [r["n"] for r in rows] == [4, 16, 64, 256, 1024]
    assert all(r["pairs_per_second"] > 0 and r["ceiling_pairs_per_second"] > 0 for r in rows)
    assert data["cases"]["batch"]["runs_per_second"] > 0
    assert "(a) paper-b" in res.stdout and "(d) sparse" in res.stdout


def test_bench_rejects_unknown_case():
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "bench", "--cases", "warp"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "warp" in res.stderr

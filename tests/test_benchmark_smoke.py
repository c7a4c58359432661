"""Smoke run of scripts/benchmark.py --quick: it runs, checks its numbers and prints its table.

No timing assertions: timings on shared machines are noise. Peers that are not installed in this
environment are skipped by the script (it says so), Lapis' own rows always run.
"""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_benchmark_quick_mode_runs_and_prints_a_table():
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "benchmark.py"), "--quick"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    out = proc.stdout
    assert proc.returncode == 0, out[-3000:] + proc.stderr[-3000:]
    assert "=== torus" in out
    assert "operation" in out and "implementation" in out and "peak MB" in out
    assert "Lapis numpy core" in out
    assert "numerical checks" in out
    assert "FAILED" not in out

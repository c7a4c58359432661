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


def test_rounds_merge_into_one_row_per_implementation():
    import importlib.util

    spec = importlib.util.spec_from_file_location("lapis_benchmark", os.path.join(ROOT, "scripts", "benchmark.py"))
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    rows = [{"op": "uniform", "impl": "lapis_op", "times": [3.0, 1.0], "peak_mb": 10.0},
            {"op": "uniform", "impl": "open3d_simple", "times": [2.0], "peak_mb": None},
            {"op": "uniform", "impl": "lapis_op", "times": [2.0, 4.0], "peak_mb": 30.0},
            {"op": "uniform", "impl": "open3d_simple", "times": [0.5], "peak_mb": 5.0}]
    merged = {r["impl"]: r for r in benchmark._merged_rows(rows)}
    assert merged["lapis_op"]["seconds"] == 1.0 and merged["lapis_op"]["median_seconds"] == 2.5
    assert merged["lapis_op"]["peak_mb"] == 30.0 and merged["lapis_op"]["times"] == [3.0, 1.0, 2.0, 4.0]
    assert merged["open3d_simple"]["seconds"] == 0.5 and merged["open3d_simple"]["peak_mb"] == 5.0


def test_benchmark_rounds_run_every_worker_in_turn():
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", "benchmark.py"), "--quick", "--rounds", "2",
         "--workers", "lapis"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "in each of 2 rounds" in proc.stdout and "FAILED" not in proc.stdout
    # every Lapis core row ran once per round, and the table shows each row once
    assert proc.stdout.count("[lapis] mean + Gaussian curvature") >= 2 * 2
    table = proc.stdout.split("=== torus")[1]
    assert table.count("Lapis numpy core (incl. topology)") == 5

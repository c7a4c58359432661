"""The README's Quick start: its commands exist, CI runs the test command, and the demo runs under $BLENDER; its core example runs."""

import os
import re
import stat
import subprocess
import sys

import numpy as np
import pytest

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def quick_start_commands():
    text = open(os.path.join(REPO_ROOT, "README.md"), encoding="utf-8").read()
    section = re.search(r"^## Quick start\n(.*?)^## ", text, re.S | re.M).group(1)
    block = re.search(r"```(?:bash)?\n(.*?)```", section, re.S).group(1)
    return [line.split("#")[0].strip() for line in block.splitlines() if line.split("#")[0].strip()]


def test_quick_start_is_two_commands_and_ci_runs_the_test_one():
    commands = quick_start_commands()
    assert commands == ["bash scripts/demo.sh", "bash scripts/test.sh"]
    ci = open(os.path.join(REPO_ROOT, ".ci", "run"), encoding="utf-8").read()
    assert "bash scripts/test.sh" in ci
    for command in commands:
        assert os.path.isfile(os.path.join(REPO_ROOT, command.split()[1]))


def _blender_stand_in(tmp_path):
    """A stand-in for `blender`: runs the --python script with this interpreter, keeping `--` and what
    follows in sys.argv, the way `blender --background --python script.py -- ARGS` hands them over."""
    shim = tmp_path / "blender"
    shim.write_text(
        "#!/usr/bin/env bash\n"
        "script=''\n"
        "while [ $# -gt 0 ]; do case \"$1\" in --python) script=\"$2\"; shift 2;; --) break;; *) shift;; esac; done\n"
        f"exec '{sys.executable}' \"$script\" \"$@\"\n")
    shim.chmod(shim.stat().st_mode | stat.S_IEXEC)
    return shim


def test_tests_run_under_a_blender_binary(tmp_path):
    pytest.importorskip("bpy")
    shim = _blender_stand_in(tmp_path)
    result = subprocess.run(["bash", os.path.join(REPO_ROOT, "scripts", "test.sh"), "-q", "-p", "no:cacheprovider",
                             "tests/test_quality.py"], capture_output=True, text=True,
                            env=dict(os.environ, BLENDER=str(shim)), timeout=300)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert f"testing with {shim}" in result.stdout and " passed" in result.stdout


def test_demo_runs_under_a_blender_binary(tmp_path):
    pytest.importorskip("bpy")
    shim = _blender_stand_in(tmp_path)
    out = tmp_path / "demo"
    result = subprocess.run(["bash", os.path.join(REPO_ROOT, "scripts", "demo.sh"), "--out", str(out)],
                            capture_output=True, text=True, env=dict(os.environ, BLENDER=str(shim)), timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == f"Outputs in {out}"
    written = sorted(os.listdir(out))
    for label in ("curvature", "smoothed", "enhanced"):
        assert f"bunny.{label}.ply" in written and f"bunny.{label}.csv" in written
    assert "bunny.curvature.gaussian_curvature.npy" in written


def test_the_readmes_core_example_runs_and_says_what_it_shows():
    text = open(os.path.join(REPO_ROOT, "README.md"), encoding="utf-8").read()
    section = text.split("## The core in plain Python", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    namespace = {}
    exec(compile(code, "README.md (the core in plain Python)", "exec"), namespace)
    V, L, H, K = (namespace[k] for k in ("V", "L", "H", "K"))
    r = np.linalg.norm(V, axis=1)
    np.testing.assert_allclose(np.einsum("ij,ij->i", L, V / r[:, None]), -2.0, rtol=0.2)  # L_B ≈ -(2/r) n
    assert abs(np.median(H) - 1.0) < 1e-3 and abs(np.median(K) - 1.0) < 1e-2  # the unit sphere
    assert namespace["V_smooth"].shape == namespace["V_sharp"].shape == V.shape

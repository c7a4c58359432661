"""Run the pytest suite inside a real Blender: ``blender --background --python scripts/run_tests_in_blender.py -- ARGS``.

Blender's bundled Python has numpy but not the test tools: they are installed
once into ``.venv/blender-site-<python version>`` with Blender's own pip and
put on ``sys.path``.
"""

import os
import subprocess
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


USAGE = """\
usage: blender --background --python scripts/run_tests_in_blender.py -- [PYTEST ARGS]

Runs the pytest suite inside a Blender binary (its bundled Python). Under the bpy module
from PyPI run pytest itself: python -m pytest tests/ [PYTEST ARGS]."""


def main():
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _lapis import in_blender_binary

    # Plain `python run_tests_in_blender.py --help` ran the whole suite: without Blender's `--`
    # (which a stand-in for Blender passes on too) it only says what it is for.
    if not in_blender_binary() and "--" not in sys.argv:
        asked = any(arg in ("-h", "--help") for arg in sys.argv[1:])
        print(USAGE, file=sys.stdout if asked else sys.stderr)
        sys.exit(0 if asked else 2)
    # (Blender answers -h before it runs any script; "-- -h" is pytest's help.)
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    site = os.path.join(REPO_ROOT, ".venv", "blender-site-%d.%d" % sys.version_info[:2])
    sys.path.insert(0, site)
    try:
        import pytest  # noqa: F401
    except ImportError:
        subprocess.run([sys.executable, "-m", "ensurepip"], check=False)
        subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--target", site,
                        "-r", os.path.join(REPO_ROOT, "requirements", "test.txt")], check=True)
        import importlib

        importlib.invalidate_caches()
    import pytest

    os.chdir(REPO_ROOT)
    sys.exit(pytest.main(args))


main()

"""Run the pytest suite inside a real Blender: ``blender --background --python scripts/run_tests_in_blender.py -- ARGS``.

Blender's bundled Python has numpy but not the test tools: they are installed
once into ``.venv/blender-site-<python version>`` with Blender's own pip and
put on ``sys.path``.
"""

import os
import subprocess
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main():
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

"""Lapis headless batch: curvature, smoothing and enhancement pipelines on mesh files.

Runs as  blender --background --python scripts/lapis_batch.py -- ARGS
and as   python scripts/lapis_batch.py ARGS            (with the bpy module from PyPI)

Every step calls the same operator as the sidebar buttons (bpy.ops.mesh.lapis_*);
this script only reads files, selects the meshes, calls the operators in order,
and writes the results.  Many inputs (files, folders, glob patterns) can run in
parallel worker processes (--jobs N).  Run with --help for the step syntax and examples.

The code is in the package lapisbatch/ beside this file (lapisbatch/__init__.py lists its modules);
this file stays the entry point, also of the --jobs worker processes.
"""

import os
import sys

# Blender runs this file without putting its folder on sys.path: the package and _lapis are there.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from lapisbatch.main import main, run_as_script  # noqa: E402,F401  (main: for a caller that imports this file)

if __name__ == "__main__":
    run_as_script()

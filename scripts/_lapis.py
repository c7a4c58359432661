"""Shared by the headless scripts: find Blender's Python API and make Lapis' operators available.

Works under ``blender --background --python script.py -- ARGS`` and under a
plain ``python script.py ARGS`` with the ``bpy`` module from PyPI.
"""

import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def script_args():
    """The script's own arguments: after ``--`` under Blender, ``sys.argv[1:]`` otherwise."""
    argv = sys.argv
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    if os.path.basename(sys.executable).lower().startswith("blender"):
        return []
    return argv[1:]


def ensure_lapis():
    """Register Lapis from this checkout unless an installed Lapis extension already provides it."""
    import bpy

    if hasattr(bpy.types, "MESH_OT_lapis_curvature"):
        return
    if REPO_ROOT not in sys.path:
        sys.path.insert(0, REPO_ROOT)
    import addon

    addon.register()

"""Shared by the headless scripts: find Blender's Python API and make Lapis' operators available.

Works under ``blender --background --python script.py -- ARGS`` and under a
plain ``python script.py ARGS`` with the ``bpy`` module from PyPI.
"""

import atexit
import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_state = {"registered": False, "atexit": False}


def script_args():
    """The script's own arguments: after ``--`` under Blender, ``sys.argv[1:]`` otherwise."""
    argv = sys.argv
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    if os.path.basename(sys.executable).lower().startswith("blender"):
        return []
    return argv[1:]


def is_bpy_module():
    """True under the ``bpy`` module from PyPI, False inside a Blender binary.

    ``bpy.app.binary_path`` is Blender's executable in the binary and empty in the module.
    """
    import bpy

    return not bpy.app.binary_path


def ensure_lapis():
    """Register Lapis from this checkout unless an installed Lapis extension already provides it.

    Returns True when this call registered it. Under the ``bpy`` module, what it registered
    is unregistered again at interpreter exit (``atexit``): the bpy 4.2 module segfaults in
    its exit handlers while Python operator classes are still registered (after an undo
    step). Inside a Blender binary, Blender unregisters add-ons itself on quit.
    Calling it again (e.g. after ``read_factory_settings``) is cheap and safe.
    """
    import bpy

    if hasattr(bpy.types, "MESH_OT_lapis_curvature"):
        return False
    if REPO_ROOT not in sys.path:
        sys.path.insert(0, REPO_ROOT)
    import addon

    addon.register()
    _state["registered"] = True
    if not _state["atexit"] and is_bpy_module():
        atexit.register(unregister_lapis)
        _state["atexit"] = True
    return True


def unregister_lapis():
    """Unregister what :func:`ensure_lapis` registered (nothing otherwise); idempotent.

    Runs by itself at exit under the ``bpy`` module; call it earlier to unregister sooner.
    """
    if not _state["registered"]:
        return
    _state["registered"] = False
    addon = sys.modules.get("addon")
    bpy = sys.modules.get("bpy")
    if addon is None or bpy is None or not hasattr(bpy.types, "MESH_OT_lapis_curvature"):
        return
    try:
        addon.unregister()
    except Exception as error:  # never turn a finished run into a failure at exit
        print(f"lapis: could not unregister the add-on at exit: {error}", file=sys.stderr)

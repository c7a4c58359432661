"""Shared by the headless scripts: find Blender's Python API and make Lapis' operators available.

Works under ``blender --background --python script.py -- ARGS`` and under a
plain ``python script.py ARGS`` with the ``bpy`` module from PyPI.
"""

import atexit
import os
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_state = {"registered": False, "atexit": False}


def in_blender_binary():
    """True when this script runs inside a Blender executable (``blender --python``), where
    ``bpy`` is loaded before any script: ``sys.executable`` is then Blender's bundled Python."""
    bpy = sys.modules.get("bpy")
    return bool(bpy is not None and getattr(getattr(bpy, "app", None), "binary_path", ""))


def script_args():
    """The script's own arguments: after ``--`` inside Blender (none without one), ``sys.argv[1:]``
    under plain Python (where a leading ``--`` is dropped, and a later one left to argparse)."""
    argv = sys.argv
    if in_blender_binary():
        return argv[argv.index("--") + 1:] if "--" in argv else []
    args = argv[1:]
    return args[1:] if args[:1] == ["--"] else args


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

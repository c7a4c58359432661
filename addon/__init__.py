"""Lapis: discrete curvature, Laplacian smoothing and feature enhancement for Blender.

The numerical core (:mod:`.core`) is plain numpy and imports without bpy.
The Blender side (:mod:`.blender`, :mod:`.operators`, :mod:`.properties`,
:mod:`.ui`) is imported only by :func:`register`, so ``import addon.core``
works in any Python.
"""

_registered_modules = []


def register():
    from . import operators, properties, ui

    if _registered_modules:
        unregister()
    for module in (properties, operators, ui):
        module.register()
        _registered_modules.append(module)


def unregister():
    while _registered_modules:
        _registered_modules.pop().unregister()

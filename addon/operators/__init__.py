"""Blender operators, one file per operator (Live Enhance's Stop beside it) and what they share (common)."""

import bpy

from ..blender import mesh_io
from ..core.parallel import stop_workers
from .common import stop_returning_memory
from .curvature import MESH_OT_lapis_curvature, recheck_stale_legend
from .enhance import MESH_OT_lapis_enhance
from .enhance_live import (MESH_OT_lapis_enhance_live, MESH_OT_lapis_enhance_live_stop, cancel_live_session,
                           forget_live_session)
from .enhance_repair import MESH_OT_lapis_enhance_repair
from .export import MESH_OT_lapis_export_values
from .principal import MESH_OT_lapis_principal_curvatures
from .smooth import MESH_OT_lapis_smooth

classes = (MESH_OT_lapis_curvature, MESH_OT_lapis_principal_curvatures, MESH_OT_lapis_smooth, MESH_OT_lapis_enhance,
           MESH_OT_lapis_enhance_repair, MESH_OT_lapis_enhance_live, MESH_OT_lapis_enhance_live_stop,
           MESH_OT_lapis_export_values)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


@bpy.app.handlers.persistent
def _forget_topologies_after_load(*_args):
    """A loaded file brings other meshes: the connectivity kept for the old ones only holds memory
    (about 0.6 GB per million vertices; batch runs load one file after another). A live
    enhancement of the old file's meshes has nothing left to follow."""
    mesh_io.forget_topologies()
    forget_live_session()


@bpy.app.handlers.persistent
def _recheck_stale_legend(*_args):
    try:
        recheck_stale_legend(bpy.context)
    except Exception as error:  # a handler must never raise into Blender's undo
        print(f"Lapis: could not recheck the legend: {error}")


UNDO_HANDLERS = (bpy.app.handlers.undo_post, bpy.app.handlers.redo_post)


def register():
    _register_classes()
    if _forget_topologies_after_load not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_forget_topologies_after_load)
    for handlers in UNDO_HANDLERS:
        if _recheck_stale_legend not in handlers:
            handlers.append(_recheck_stale_legend)


def unregister():
    cancel_live_session()  # (before its operator class goes)
    if _forget_topologies_after_load in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_forget_topologies_after_load)
    for handlers in UNDO_HANDLERS:
        if _recheck_stale_legend in handlers:
            handlers.remove(_recheck_stale_legend)
    stop_returning_memory()
    mesh_io.forget_topologies()  # and the memory kept for the next call
    _unregister_classes()
    stop_workers()  # (started again on the next big mesh after enabling)

"""Blender operators, one file per operator."""

import bpy

from .curvature import MESH_OT_lapis_curvature
from .enhance import MESH_OT_lapis_enhance
from .enhance_live import MESH_OT_lapis_enhance_live, MESH_OT_lapis_enhance_live_stop
from .enhance_repair import MESH_OT_lapis_enhance_repair
from .export import MESH_OT_lapis_export_values
from .principal import MESH_OT_lapis_principal_curvatures
from .smooth import MESH_OT_lapis_smooth

classes = (MESH_OT_lapis_curvature, MESH_OT_lapis_principal_curvatures, MESH_OT_lapis_smooth, MESH_OT_lapis_enhance,
           MESH_OT_lapis_enhance_repair, MESH_OT_lapis_enhance_live, MESH_OT_lapis_enhance_live_stop,
           MESH_OT_lapis_export_values)
register, unregister = bpy.utils.register_classes_factory(classes)

"""Blender operators, one file per operator."""

import bpy

from .curvature import MESH_OT_lapis_curvature
from .enhance import MESH_OT_lapis_enhance
from .smooth import MESH_OT_lapis_smooth

classes = (MESH_OT_lapis_curvature, MESH_OT_lapis_smooth, MESH_OT_lapis_enhance)
register, unregister = bpy.utils.register_classes_factory(classes)

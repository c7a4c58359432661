"""The "Lapis" tab of the 3D Viewport's sidebar, mirroring the exercise's menu."""

import bpy

from .operators.enhance_live import live_running
from .properties import LEGEND_SWATCHES


def draw_mask(layout, settings, context):
    obj = context.active_object
    if obj is not None and obj.type == "MESH" and obj.vertex_groups:
        row = layout.row(align=True)
        row.prop_search(settings, "vertex_group", obj, "vertex_groups", text="Mask")
        row.prop(settings, "invert_vertex_group", text="", icon="ARROW_LEFTRIGHT")


class LapisPanelMixin:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Lapis"

    @classmethod
    def poll(cls, context):
        return context.mode in {"OBJECT", "EDIT_MESH"}


class VIEW3D_PT_lapis(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Lapis"

    def draw(self, context):
        layout = self.layout
        obj = context.active_object
        if obj is None or obj.type != "MESH":
            layout.label(text="Select a mesh object", icon="INFO")
        elif context.mode == "EDIT_MESH":
            layout.label(text="Edit Mode: selected vertices only", icon="VERTEXSEL")
        else:
            layout.label(text=f"{len(obj.data.vertices):,} vertices", icon="MESH_DATA")


class VIEW3D_PT_lapis_curvature(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Curvature"
    bl_parent_id = "VIEW3D_PT_lapis"

    def draw(self, context):
        settings = context.scene.lapis
        layout = self.layout
        col = layout.column(align=True)
        for kind, text in (("UNIFORM_MEAN", "Uniform Laplacian"), ("MEAN", "Laplace-Beltrami"),
                           ("GAUSSIAN", "Gaussian")):
            op = col.operator("mesh.lapis_curvature", text=text)
            op.kind = kind
            op.area = settings.area
            op.signed = settings.signed
            op.range_mode = settings.range_mode
            op.percentile = settings.percentile
            op.range_min = settings.range_min
            op.range_max = settings.range_max
            op.use_evaluated = settings.use_evaluated
        op = col.operator("mesh.lapis_principal_curvatures", text="Principal / Shape Index")
        op.area = settings.area
        op.use_evaluated = settings.use_evaluated
        layout.use_property_split = True
        layout.prop(settings, "area")
        layout.prop(settings, "signed")
        layout.prop(settings, "range_mode")
        if settings.range_mode == "PERCENTILE":
            layout.prop(settings, "percentile")
        else:
            col = layout.column(align=True)
            col.prop(settings, "range_min")
            col.prop(settings, "range_max")
        if settings.legend_attribute:
            box = layout.box()
            box.label(text=f"{settings.legend_attribute} ({settings.legend_colormap})")
            row = box.row(align=True)
            for i in range(LEGEND_SWATCHES):
                row.prop(settings, f"legend_color_{i}", text="")
            row = box.row()
            row.label(text=f"{settings.legend_min:.4g}")
            row.label(text=f"{settings.legend_max:.4g}")
            if settings.legend_histogram:
                box.label(text=settings.legend_histogram)
            if settings.legend_undefined:
                box.label(text=f"{settings.legend_undefined:,} without value: grey")
            box.operator("mesh.lapis_export_values", text="Export Values…", icon="EXPORT")
        layout.prop(settings, "use_evaluated")


class VIEW3D_PT_lapis_smooth(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Smooth"
    bl_parent_id = "VIEW3D_PT_lapis"

    def draw(self, context):
        settings = context.scene.lapis
        layout = self.layout
        col = layout.column(align=True)
        for methods in ((("UNIFORM", "Uniform"), ("COTAN", "Laplace-Beltrami")),
                        (("TAUBIN", "Taubin"), ("IMPLICIT", "Implicit"))):
            row = col.row(align=True)
            for method, text in methods:
                op = row.operator("mesh.lapis_smooth", text=text)
                op.method = method
                op.iterations = settings.iterations
                op.step = settings.step
                op.vertex_group = settings.vertex_group
                op.invert_vertex_group = settings.invert_vertex_group
                op.clamp_weights = settings.clamp_weights
                op.taubin_laplacian = settings.taubin_laplacian
                op.pass_band = settings.pass_band
                op.time_step = settings.time_step
                op.preserve_volume = settings.preserve_volume
        layout.use_property_split = True
        layout.prop(settings, "iterations")
        layout.prop(settings, "step")
        draw_mask(layout, settings, context)
        layout.prop(settings, "clamp_weights")
        sub = layout.column(heading="Taubin")
        sub.prop(settings, "taubin_laplacian")
        sub.prop(settings, "pass_band")
        sub = layout.column(heading="Implicit")
        sub.prop(settings, "time_step")
        sub.prop(settings, "preserve_volume")


class VIEW3D_PT_lapis_enhance(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Enhance"
    bl_parent_id = "VIEW3D_PT_lapis"

    def draw(self, context):
        settings = context.scene.lapis
        layout = self.layout
        row = layout.row(align=True)
        for method, text in (("UNIFORM", "Uniform"), ("COTAN", "Laplace-Beltrami")):
            op = row.operator("mesh.lapis_enhance", text=text)
            op.method = method
            op.iterations = settings.iterations
            op.alpha = settings.alpha
            op.step = settings.step
            op.clamp_weights = settings.clamp_weights
            op.vertex_group = settings.vertex_group
            op.invert_vertex_group = settings.invert_vertex_group
        layout.use_property_split = True
        layout.prop(settings, "iterations")
        layout.prop(settings, "alpha")
        draw_mask(layout, settings, context)
        box = layout.box()
        if live_running():
            box.label(text="Live: drag Alpha above", icon="REC")
            row = box.row(align=True)
            row.operator("mesh.lapis_enhance_live_stop", text="Apply").action = "APPLY"
            row.operator("mesh.lapis_enhance_live_stop", text="Cancel").action = "CANCEL"
        else:
            op = box.operator("mesh.lapis_enhance_live", text="Live Enhance", icon="PLAY")
            op.iterations = settings.iterations
            op.alpha = settings.alpha
            op.step = settings.step
            op.vertex_group = settings.vertex_group
            op.invert_vertex_group = settings.invert_vertex_group
        box = layout.box()
        box.label(text="Enhance and Repair (Figure 7)")
        box.prop(settings, "rounds")
        box.prop(settings, "repair_iterations")
        op = box.operator("mesh.lapis_enhance_repair", text="Enhance and Repair")
        op.rounds = settings.rounds
        op.repair_iterations = settings.repair_iterations
        op.iterations = settings.iterations
        op.alpha = settings.alpha
        op.step = settings.step
        op.vertex_group = settings.vertex_group
        op.invert_vertex_group = settings.invert_vertex_group


classes = (VIEW3D_PT_lapis, VIEW3D_PT_lapis_curvature, VIEW3D_PT_lapis_smooth, VIEW3D_PT_lapis_enhance)
register, unregister = bpy.utils.register_classes_factory(classes)

"""The "Lapis" tab of the 3D Viewport's sidebar, mirroring the exercise's menu."""

import bmesh
import bpy

from .operators.common import no_targets_reason, target_objects
from .operators.enhance_live import live_running
from .operators.smooth import draw_vertex_group
from .properties import LEGEND_SWATCHES


def draw_mask(layout, settings, context):
    draw_vertex_group(layout, settings, context, text="Mask", only_if_groups=True)


def button(layout, idname, settings, text, icon="NONE", **fixed):
    """An operator button that carries the sidebar's settings.

    Every scene setting whose name is also a property of the operator is
    passed on (iterations, α, step, mask, colour range …), then ``fixed``
    (the button's own kind or method).
    """
    op = layout.operator(idname, text=text, icon=icon)
    names = op.bl_rna.properties.keys()
    for name in settings.bl_rna.properties.keys():
        if name in names and name != "rna_type" and name not in fixed:
            setattr(op, name, getattr(settings, name))
    for name, value in fixed.items():
        setattr(op, name, value)
    return op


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
        targets = target_objects(context)
        if not targets:
            layout.label(text=no_targets_reason(context), icon="INFO")
            return
        # (In Edit Mode the edit mesh's count: the mesh's own is from entering it.)
        vertices = sum(len(bmesh.from_edit_mesh(obj.data).verts) if obj.mode == "EDIT" else len(obj.data.vertices)
                       for obj in targets)
        whose = f" of {len(targets)} objects" if len(targets) > 1 else ""
        layout.label(text=f"{vertices:,} vertices{whose}", icon="MESH_DATA")
        if context.mode == "EDIT_MESH":
            layout.label(text="Smooth, Enhance: selected vertices only", icon="VERTEXSEL")


class VIEW3D_PT_lapis_curvature(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Curvature"
    bl_parent_id = "VIEW3D_PT_lapis"

    def draw(self, context):
        settings = context.scene.lapis
        layout = self.layout
        col = layout.column(align=True)
        for kind, text in (("UNIFORM_MEAN", "Uniform Laplacian"), ("MEAN", "Laplace-Beltrami"),
                           ("GAUSSIAN", "Gaussian")):
            button(col, "mesh.lapis_curvature", settings, text, kind=kind)
        # (The operator's own mixed Voronoi area, as F3 and scripts get it: with the barycentric
        # reference an icosphere's valence-5 vertices keep H = 1.15/r; the redo panel changes it.)
        button(col, "mesh.lapis_principal_curvatures", settings, "Principal / Shape Index", area="VORONOI")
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
            if settings.legend_stale:
                box.label(text="Smoothed or enhanced since: compute again", icon="ERROR")
            box.operator("mesh.lapis_export_values", text="Export Values…", icon="EXPORT")
        layout.prop(settings, "use_evaluated")


class VIEW3D_PT_lapis_smooth(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Smooth"
    bl_parent_id = "VIEW3D_PT_lapis"

    def draw(self, context):
        settings = context.scene.lapis
        layout = self.layout
        layout.enabled = not live_running()  # (its buttons wait anyway; its settings would add undo steps)
        col = layout.column(align=True)
        for methods in ((("UNIFORM", "Uniform"), ("COTAN", "Laplace-Beltrami")),
                        (("TAUBIN", "Taubin"), ("IMPLICIT", "Implicit"))):
            row = col.row(align=True)
            for method, text in methods:
                # Implicit steps are solves, not iterations: its own count (10 took 55 s at 460k vertices).
                steps = {"iterations": settings.implicit_steps} if method == "IMPLICIT" else {}
                button(row, "mesh.lapis_smooth", settings, text, method=method, **steps)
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
        sub.prop(settings, "implicit_steps")
        sub.prop(settings, "preserve_volume")


class VIEW3D_PT_lapis_enhance(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Enhance"
    bl_parent_id = "VIEW3D_PT_lapis"

    def draw(self, context):
        settings = context.scene.lapis
        layout = self.layout
        if live_running():
            # Only what acts on the session: every other setting edited now would add an undo
            # step holding the enhanced mesh, and change nothing the session shows.
            box = layout.box()
            box.label(text="Live: drag Live Alpha, then Apply or Cancel", icon="REC")
            box.use_property_split = True
            box.prop(context.window_manager, "lapis_live_alpha")  # (no undo steps while dragged)
            row = box.row(align=True)
            row.operator("mesh.lapis_enhance_live_stop", text="Apply").action = "APPLY"
            row.operator("mesh.lapis_enhance_live_stop", text="Cancel").action = "CANCEL"
            return
        row = layout.row(align=True)
        for method, text in (("UNIFORM", "Uniform"), ("COTAN", "Laplace-Beltrami")):
            button(row, "mesh.lapis_enhance", settings, text, method=method)
        layout.use_property_split = True
        layout.prop(settings, "iterations")
        layout.prop(settings, "alpha")
        layout.prop(settings, "step")  # (shared with the Smooth panel)
        draw_mask(layout, settings, context)
        layout.prop(settings, "clamp_weights")  # (Laplace-Beltrami; shared with the Smooth panel)
        box = layout.box()
        box.prop(settings, "method")  # the buttons above choose their own
        button(box, "mesh.lapis_enhance_live", settings, "Live Enhance", icon="PLAY")
        box.prop(settings, "live_curvature")
        box = layout.box()
        box.label(text="Enhance and Repair (Figure 7)")
        box.prop(settings, "rounds")
        box.prop(settings, "repair_iterations")
        button(box, "mesh.lapis_enhance_repair", settings, "Enhance and Repair")


classes = (VIEW3D_PT_lapis, VIEW3D_PT_lapis_curvature, VIEW3D_PT_lapis_smooth, VIEW3D_PT_lapis_enhance)
register, unregister = bpy.utils.register_classes_factory(classes)

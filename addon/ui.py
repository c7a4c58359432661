"""The "Lapis" tab of the 3D Viewport's sidebar, mirroring the exercise's menu."""

import bmesh
import bpy

from .operators.common import no_targets_reason, target_objects
from .operators.enhance_live import live_running
from .operators.curvature import ATTRIBUTE_NAMES, KIND_LABEL
from .operators.principal import QUANTITY_LABEL, SHAPE_INDEX_NAMES
from .operators.smooth import draw_vertex_group
from .properties import LEGEND_SWATCHES


def draw_mask(layout, settings, context):
    """The vertex-group row, named as in the redo panel and Blender's own modifiers."""
    draw_vertex_group(layout, settings, context, only_if_groups=True)


def button(layout, idname, settings, text, icon="NONE", **fixed):
    """An operator button that carries the sidebar's settings.

    Every scene setting whose name is also a property of the operator is
    passed on (iterations, α, step, mask, color range …), then ``fixed``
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


#: What the legend's numbers mean where they name shapes (the shape index's fixed range -1 to 1).
SHAPE_NAMES = {"shape_index": SHAPE_INDEX_NAMES}

#: The legend's title for each attribute it can show: the curvature kinds as the reports name
#: them, the principal quantities as the operator's Show menu does.
LEGEND_TITLES = {**{ATTRIBUTE_NAMES[kind]: label for kind, label in KIND_LABEL.items()}, **QUANTITY_LABEL}

#: Modes the operators work in (their poll says so in the others).
MODES = {"OBJECT", "EDIT_MESH"}


class LapisPanelMixin:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Lapis"

    @classmethod
    def poll(cls, context):
        return context.mode in MODES


class VIEW3D_PT_lapis(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Lapis"

    @classmethod
    def poll(cls, context):
        return True  # (in Sculpt or Weight Paint mode it says why its buttons are gone)

    def draw(self, context):
        layout = self.layout
        if context.mode not in MODES:
            layout.label(text="Switch to Object Mode or mesh Edit Mode", icon="INFO")
            return
        targets = target_objects(context)
        if not targets:
            layout.label(text=no_targets_reason(context), icon="INFO")
            return
        # (In Edit Mode the edit mesh's count: the mesh's own is from entering it.)
        vertices = sum(len(bmesh.from_edit_mesh(obj.data).verts) if obj.mode == "EDIT" else len(obj.data.vertices)
                       for obj in targets)
        whose = f" of {len(targets)} objects" if len(targets) > 1 else ""
        layout.label(text=f"{vertices:,} {'vertex' if vertices == 1 else 'vertices'}{whose}", icon="MESH_DATA")
        if context.mode == "EDIT_MESH":
            layout.label(text="Smooth, Enhance: selected vertices only", icon="VERTEXSEL")


class VIEW3D_PT_lapis_curvature(LapisPanelMixin, bpy.types.Panel):
    bl_label = "Curvature"
    bl_parent_id = "VIEW3D_PT_lapis"

    def draw(self, context):
        settings = context.scene.lapis
        layout = self.layout
        layout.enabled = not live_running()  # (as the Smooth panel: its settings would add undo steps)
        col = layout.column(align=True)
        for kind, text in (("UNIFORM_MEAN", "Uniform Laplacian"), ("MEAN", "Laplace-Beltrami"),
                           ("GAUSSIAN", "Gaussian")):
            button(col, "mesh.lapis_curvature", settings, text, kind=kind)
        # (The operator's own mixed Voronoi area, as F3 and scripts get it: with the barycentric
        # reference an icosphere's valence-5 vertices keep H = 1.15/r; the redo panel changes it.)
        button(col, "mesh.lapis_principal_curvatures", settings, "Principal / Shape Index", area="VORONOI")
        layout.use_property_split = True
        layout.prop(settings, "area")
        if settings.area != "VORONOI":
            layout.label(text="Principal / Shape Index: mixed Voronoi", icon="INFO")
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
            title = LEGEND_TITLES.get(settings.legend_attribute, settings.legend_attribute)
            box.label(text=f"{title} ({settings.legend_colormap})")
            row = box.row(align=True)
            for i in range(LEGEND_SWATCHES):
                row.prop(settings, f"legend_color_{i}", text="")
            row = box.row()
            row.label(text=f"{settings.legend_min:.4g}")
            row.label(text=f"{settings.legend_max:.4g}")
            if settings.legend_attribute in SHAPE_NAMES:  # (its fixed range: the numbers are shapes)
                box.label(text=SHAPE_NAMES[settings.legend_attribute])
            if settings.legend_histogram:
                box.label(text=settings.legend_histogram)
            if settings.legend_undefined:
                box.label(text=f"{settings.legend_undefined:,} without a value: gray")
            if settings.legend_stale:
                box.label(text="Smoothed or enhanced since: compute again", icon="ERROR")
            box.operator("mesh.lapis_export_values", text="Export Curvature Values…", icon="EXPORT")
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
        box.label(text="Enhance, Repair Folds, Repeat")
        box.prop(settings, "rounds")
        box.prop(settings, "repair_iterations")
        button(box, "mesh.lapis_enhance_repair", settings, "Enhance and Repair")


class VIEW3D_MT_lapis(bpy.types.Menu):
    """Every Lapis operator with the sidebar's settings, as its buttons pass them, in the Object and
    Mesh menus (so F3 finds them); the redo panel adjusts each call. (Left unset, a property would
    take the operator's last-used value: 2 iterations after an Implicit call, another mesh's mask.)"""

    bl_label = "Lapis"
    # (Its tooltip: without it, Blender would show the docstring above.)
    bl_description = "Every Lapis operator, with the sidebar's settings (the redo panel adjusts each call)"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.lapis
        for kind, text in (("UNIFORM_MEAN", "Uniform Laplacian"), ("MEAN", "Laplace-Beltrami"),
                           ("GAUSSIAN", "Gaussian")):
            button(layout, "mesh.lapis_curvature", settings, f"Curvature: {text}", kind=kind)
        button(layout, "mesh.lapis_principal_curvatures", settings, "Curvature: Principal / Shape Index",
               area="VORONOI")  # (as the sidebar's button)
        layout.operator("mesh.lapis_export_values", text="Export Curvature Values…")
        layout.separator()
        for method, text in (("UNIFORM", "Uniform"), ("COTAN", "Laplace-Beltrami"), ("TAUBIN", "Taubin"),
                             ("IMPLICIT", "Implicit")):
            steps = {"iterations": settings.implicit_steps} if method == "IMPLICIT" else {}
            button(layout, "mesh.lapis_smooth", settings, f"Smooth: {text}", method=method, **steps)
        layout.separator()
        for method, text in (("UNIFORM", "Uniform"), ("COTAN", "Laplace-Beltrami")):
            button(layout, "mesh.lapis_enhance", settings, f"Enhance: {text}", method=method)
        button(layout, "mesh.lapis_enhance_live", settings, "Live Enhance")
        button(layout, "mesh.lapis_enhance_repair", settings, "Enhance and Repair")


def draw_menu_entry(self, context):
    self.layout.separator()
    self.layout.menu(VIEW3D_MT_lapis.__name__)


#: Where the Lapis menu is added: the 3D Viewport's Object menu and, in Edit Mode, its Mesh menu.
PARENT_MENUS = ("VIEW3D_MT_object", "VIEW3D_MT_edit_mesh")

classes = (VIEW3D_PT_lapis, VIEW3D_PT_lapis_curvature, VIEW3D_PT_lapis_smooth, VIEW3D_PT_lapis_enhance,
           VIEW3D_MT_lapis)
_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()
    for name in PARENT_MENUS:
        getattr(bpy.types, name).append(draw_menu_entry)


def unregister():
    for name in PARENT_MENUS:
        getattr(bpy.types, name).remove(draw_menu_entry)
    _unregister_classes()

"""``mesh.lapis_enhance``: feature enhancement (geometric unsharp masking)."""

import bpy
from bpy.props import EnumProperty

from ..core.enhancement import blend
from ..properties import (METHOD_ITEMS, alpha_property, clamp_weights_property, invert_vertex_group_property,
                          iterations_property, step_property, vertex_group_property)
from .common import (SMOOTHING_PREPARATIONS, LapisOperatorMixin, describe, duration, load_targets, report_summary,
                     reusing_memory, typed)
from .smooth import (ENHANCE_CHANGE, METHOD_LABEL, draw_method, draw_vertex_group, fixed_advice, flip_advice,
                     idle_setting, mirror_note, plural, smooth_targets, stale_values_note, unmoved_note, write_all)


class MESH_OT_lapis_enhance(LapisOperatorMixin, bpy.types.Operator):
    """Exaggerate detail: x* = x_out + alpha (x_in - x_out), x_out the smoothed mesh"""

    bl_idname = "mesh.lapis_enhance"
    bl_label = "Lapis Enhance"

    method: EnumProperty(name="Method", items=METHOD_ITEMS, default="COTAN",
                         description="The smoothing the mesh is enhanced against (x* = x_out + alpha (x_in - x_out))")
    clamp_weights: clamp_weights_property()
    iterations: iterations_property()
    alpha: alpha_property()
    step: step_property()
    vertex_group: vertex_group_property()
    invert_vertex_group: invert_vertex_group_property()

    @classmethod
    def description(cls, context, properties):
        # One tooltip per button (Uniform, Laplace-Beltrami) instead of the class's.
        label = METHOD_LABEL.get(properties.method)
        return (f"Exaggerate detail: x* = x_out + alpha (x_in - x_out), x_out the mesh after Iterations of {label} "
                "smoothing (Edit Mode: the selected vertices)" if label else cls.__doc__)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        draw_method(layout, self)
        for name in ("iterations", "alpha", "step"):
            layout.prop(self, name)
        draw_vertex_group(layout, self, context)

    @reusing_memory
    def execute(self, context):
        start = self.clock()
        targets = load_targets(self, context, need_selection=True,
                               prepare=SMOOTHING_PREPARATIONS.get(self.method, ()))
        if targets is None:
            return {"CANCELLED"}
        smoothed = smooth_targets(self, context, targets, self.method, self.iterations, typed(self.step),
                                  self.clamp_weights)
        if smoothed is None:
            return {"CANCELLED"}
        alpha = typed(self.alpha)
        try:
            results = [blend(d.positions, s, alpha) for d, s in zip(targets, smoothed)]
        except ValueError as error:
            self.report({"ERROR"}, f"{error} (mesh left unchanged)")
            return {"CANCELLED"}
        flipped = write_all(self, targets, results)
        if flipped is None:
            return {"CANCELLED"}
        stuck = fixed_advice(targets)
        level = {"WARNING"} if flipped or stuck else {"INFO"}
        clamp = ", weights clamped" if self.clamp_weights and self.method == "COTAN" else ""
        report_summary(self, level, f"Enhanced {describe(targets, selection=True)} in {duration(self.clock() - start)} "
                                    f"({METHOD_LABEL[self.method]}{clamp}, {plural(self.iterations, 'iteration')}, "
                                    f"alpha {self.alpha:g})" + mirror_note(targets)
                             + flip_advice(flipped, targets, ENHANCE_CHANGE) + stuck
                             + unmoved_note(targets, stuck, idle_setting(self.iterations, typed(self.step), alpha))
                             + stale_values_note(context, targets))
        return {"FINISHED"}

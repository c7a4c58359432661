"""``mesh.lapis_principal_curvatures``: k1, k2, shape index and curvedness as attributes."""

import bpy
import numpy as np
from bpy.props import EnumProperty

from ..blender.mesh_io import note_values_computed, write_point_values
from ..core.curvature import FLOAT32_ROUNDING, curvedness, flat_curvedness, principal_curvatures, shape_index
from ..properties import AREA_ITEMS
from .common import (LapisOperatorMixin, describe, duration, load_targets, outward, report_summary,
                     report_wound_inward, report_zero_area, reusing_memory)
from .curvature import COLOR_SUFFIX, ColorRangeMixin, summary, too_large_for_attributes

#: The shapes the shape index's numbers stand for.
SHAPE_INDEX_NAMES = "-1 cup, -0.5 rut, 0 saddle, 0.5 ridge, 1 cap"
#: What each attribute holds; the color attribute shows the one chosen in ``display``.
QUANTITIES = (
    ("principal_curvature_max", "Maximum Principal", "k1 = H + sqrt(H² - K), signed (1/length)"),
    ("principal_curvature_min", "Minimum Principal", "k2 = H - sqrt(H² - K), signed (1/length)"),
    ("shape_index", "Shape Index", f"(2/π) atan((k1 + k2)/(k1 - k2)): {SHAPE_INDEX_NAMES}"),
    ("curvedness", "Curvedness", "sqrt((k1² + k2²)/2): how strongly curved (1/length)"),
)


#: Each quantity as the Show menu names it.
QUANTITY_LABEL = {name: label for name, label, _ in QUANTITIES}


class MESH_OT_lapis_principal_curvatures(ColorRangeMixin, LapisOperatorMixin, bpy.types.Operator):
    """Principal curvatures, shape index and curvedness from signed mean and Gaussian curvature"""

    bl_idname = "mesh.lapis_principal_curvatures"
    bl_label = "Lapis Principal Curvatures"

    area: EnumProperty(name="Area", items=AREA_ITEMS, default="VORONOI",
                       description="Vertex area of the underlying mean and Gaussian curvature")
    display: EnumProperty(name="Show", items=[(a, b, c) for a, b, c in QUANTITIES], default="shape_index",
                          description="Which quantity the color attribute shows")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "area")
        layout.prop(self, "display")
        if self.display != "shape_index":
            self.draw_range(layout)
        else:
            layout.prop(self, "use_evaluated")

    @reusing_memory
    def execute(self, context):
        start = self.clock()
        targets = load_targets(self, context, evaluated=self.use_evaluated, orientation_matters=True,
                               coincident=True, prepare=("corner_plan",),
                               writes=[name for name, _, _ in QUANTITIES] + [self.display + COLOR_SUFFIX])
        if targets is None:
            return {"CANCELLED"}
        computed = []
        for data in targets:
            # (vertices of triangles with coincident vertices are undefined already: meaningless angles)
            k1, k2, defined = principal_curvatures(data.positions, data.topology, area=self.area.lower(),
                                                  rounding=FLOAT32_ROUNDING)  # (Blender's positions)
            report_zero_area(self, data, defined, self.area.lower())
            if report_wound_inward(self, data, self.area.lower()):  # towards the outside: max and min swap
                k1, k2 = outward(k2, defined), outward(k1, defined)
            values = {
                "principal_curvature_max": k1,
                "principal_curvature_min": k2,
                # Flat within rounding (a plane stored in float32): 0, not a shape drawn from noise.
                "shape_index": shape_index(k1, k2, defined, flat_below=flat_curvedness(data.positions, data.topology,
                                                                                   rounding=FLOAT32_ROUNDING)),
                "curvedness": curvedness(k1, k2, defined),
            }
            computed.append((values, defined))
        # (the larger |k| of the two decides: curvedness is at most that, the shape index at most 1)
        largest = [(np.maximum(np.abs(values["principal_curvature_max"]), np.abs(values["principal_curvature_min"])),
                    defined) for values, defined in computed]
        too_large = too_large_for_attributes(targets, largest, "Principal curvature")
        if too_large:
            self.report({"ERROR"}, too_large)
            return {"CANCELLED"}
        shown = []
        for data, (values, defined) in zip(targets, computed):
            for name, v in values.items():
                if name != self.display:
                    write_point_values(data, name, v)
            note_values_computed(data, [name for name in values if name != self.display])
            shown.append((values[self.display], defined))
        colormap = "viridis" if self.display == "curvedness" else "coolwarm"
        first = self.publish(context, targets, self.display, shown, colormap)
        report_summary(self, {"INFO"}, f"Principal curvatures of {describe(targets)} in "
                                       f"{duration(self.clock() - start)}; {QUANTITY_LABEL[self.display]}: "
                                       f"{summary(*first, targets, self.display)}")
        return {"FINISHED"}

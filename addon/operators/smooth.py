"""``mesh.lapis_smooth``: uniform or Laplace–Beltrami smoothing of the selected meshes."""

import bpy
import numpy as np
from bpy.props import EnumProperty

from ..blender.mesh_io import write_positions
from ..core.quality import count_flipped_triangles
from ..core.smoothing import smooth
from ..properties import METHOD_ITEMS, iterations_property, step_property
from .common import LapisOperatorMixin, Progress, describe, load_targets, typed

METHOD_LABEL = {"UNIFORM": "uniform", "COTAN": "Laplace-Beltrami"}


def smooth_targets(context, targets, method, iterations, step):
    """Smoothed positions ``(n,3) float64`` of every target, nothing written yet.

    Edit Mode smooths the selected vertices only.
    """
    progress = Progress(context, iterations * len(targets))
    try:
        results = []
        for k, data in enumerate(targets):
            weights = data.selected.astype(float) if data.edit_mode else None
            results.append(smooth(data.positions, data.topology, method, iterations, step, weights,
                                  progress.callback(k * iterations)))
        return results
    finally:
        progress.end()


def write_all(operator, targets, results):
    """Write every result once, or nothing if any would not fit Blender's float32 positions.

    Returns the number of flipped triangles, or None when refused.
    """
    limit = float(np.finfo(np.float32).max) / 2
    for data, after in zip(targets, results):
        if not (np.isfinite(after).all() and np.abs(after).max(initial=0.0) < limit):
            operator.report({"ERROR"}, f"'{data.object.name}': the result would overflow Blender's "
                                       "coordinates; use a smaller alpha (mesh left unchanged)")
            return None
    flipped = 0
    for data, after in zip(targets, results):
        before = data.positions
        write_positions(data, after, changed=(after != before).any(axis=1))
        flipped += count_flipped_triangles(before, after, data.topology)
    return flipped


def flip_advice(flipped):
    if not flipped:
        return ""
    return (f"; {flipped:,} triangle{'s' if flipped != 1 else ''} flipped: "
            "try 2 iterations of uniform smoothing")


class MESH_OT_lapis_smooth(LapisOperatorMixin, bpy.types.Operator):
    """Smooth the mesh with a Laplacian: uniform or Laplace-Beltrami (Edit Mode: selected vertices)"""

    bl_idname = "mesh.lapis_smooth"
    bl_label = "Lapis Smooth"

    method: EnumProperty(name="Method", items=METHOD_ITEMS, default="UNIFORM")
    iterations: iterations_property()
    step: step_property()

    def execute(self, context):
        start = self.clock()
        targets = load_targets(self, context, need_selection=True)
        if targets is None:
            return {"CANCELLED"}
        results = smooth_targets(context, targets, self.method, self.iterations, typed(self.step))
        flipped = write_all(self, targets, results)
        if flipped is None:
            return {"CANCELLED"}
        level = {"WARNING"} if flipped else {"INFO"}
        self.report(level, f"Smoothed {describe(targets)} in {self.clock() - start:.2f} s "
                           f"({METHOD_LABEL[self.method]}, {self.iterations} iterations)"
                    + flip_advice(flipped))
        return {"FINISHED"}

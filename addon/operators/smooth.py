"""``mesh.lapis_smooth``: uniform or Laplace–Beltrami smoothing of the selected meshes."""

import bpy
import numpy as np
from bpy.props import EnumProperty

from ..blender.mesh_io import read_vertex_group, write_positions
from ..core.quality import count_flipped_triangles
from ..core.clamped import smooth_clamped
from ..properties import (METHOD_ITEMS, clamp_weights_property, invert_vertex_group_property, iterations_property,
                          step_property, vertex_group_property)
from .common import LapisOperatorMixin, Progress, describe, load_targets, typed

METHOD_LABEL = {"UNIFORM": "uniform", "COTAN": "Laplace-Beltrami"}


def vertex_weights(operator, data):
    """Per-vertex step factor of one target: Edit-Mode selection times the chosen vertex group.

    Returns None when every vertex may move fully, and False (after an ERROR
    report) when the group does not exist.
    """
    weights = data.selected.astype(float) if data.edit_mode else None
    name = operator.vertex_group
    if name:
        if name not in data.object.vertex_groups:
            operator.report({"ERROR"}, f"'{data.object.name}' has no vertex group '{name}'")
            return False
        group = read_vertex_group(data.object, name, operator.invert_vertex_group)
        weights = group if weights is None else weights * group
    return weights


def smooth_targets(operator, context, targets, method, iterations, step, clamp_weights=False):
    """Smoothed positions ``(n,3) float64`` of every target, nothing written yet (None if refused).

    Edit Mode smooths the selected vertices only; a vertex group scales each
    vertex's step by its weight (0 pins, 1 moves fully). ``clamp_weights``:
    Laplace-Beltrami with each cotan edge weight clamped to >= 0.
    """
    weights = [vertex_weights(operator, data) for data in targets]
    if any(w is False for w in weights):
        return None
    progress = Progress(context, iterations * len(targets))
    try:
        results = []
        for k, (data, w) in enumerate(zip(targets, weights)):
            try:
                results.append(smooth_clamped(data.positions, data.topology, method, iterations, step, w,
                                              progress.callback(k * iterations), clamp_weights=clamp_weights))
            except ValueError as error:  # the core refuses results it cannot represent
                operator.report({"ERROR"}, f"'{data.object.name}': {error} (mesh left unchanged)")
                return None
        return results
    finally:
        progress.end()


def draw_vertex_group(layout, operator, context):
    obj = context.active_object
    if obj is not None and obj.type == "MESH":
        row = layout.row(align=True)
        row.prop_search(operator, "vertex_group", obj, "vertex_groups", text="Vertex Group")
        row.prop(operator, "invert_vertex_group", text="", icon="ARROW_LEFTRIGHT")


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


def fixed_advice(targets):
    """A note when no vertex can move at all (every one fixed or unselected), else ""."""
    if any((~d.topology.fixed_vertices & d.selected).any() for d in targets):
        return ""
    return ("; nothing moved: every vertex is on a boundary, a non-manifold edge or a bow-tie "
            "(or not selected), and those never move")


def draw_method(layout, operator):
    layout.prop(operator, "method")
    if operator.method == "COTAN":
        layout.prop(operator, "clamp_weights")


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
    clamp_weights: clamp_weights_property()
    iterations: iterations_property()
    step: step_property()
    vertex_group: vertex_group_property()
    invert_vertex_group: invert_vertex_group_property()

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        draw_method(layout, self)
        for name in ("iterations", "step"):
            layout.prop(self, name)
        draw_vertex_group(layout, self, context)

    def execute(self, context):
        start = self.clock()
        targets = load_targets(self, context, need_selection=True)
        if targets is None:
            return {"CANCELLED"}
        results = smooth_targets(self, context, targets, self.method, self.iterations, typed(self.step),
                                 self.clamp_weights)
        if results is None:
            return {"CANCELLED"}
        flipped = write_all(self, targets, results)
        if flipped is None:
            return {"CANCELLED"}
        stuck = fixed_advice(targets)
        level = {"WARNING"} if flipped or stuck else {"INFO"}
        clamp = ", weights clamped" if self.clamp_weights and self.method == "COTAN" else ""
        self.report(level, f"Smoothed {describe(targets)} in {self.clock() - start:.2f} s "
                           f"({METHOD_LABEL[self.method]}{clamp}, {self.iterations} iterations)"
                    + flip_advice(flipped) + stuck)
        return {"FINISHED"}

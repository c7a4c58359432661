"""``mesh.lapis_curvature``: per-vertex curvature as a FLOAT attribute and a color attribute."""

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty

from ..blender.mesh_io import (VALUES_POSITIONS, MeshData, note_values_computed, read_point_attributes,
                               read_positions, read_synced_positions, remove_point_attribute,
                               restore_values_records, stale_values, values_records, write_point_colors,
                               write_point_values)
from ..core.colormap import color_range, map_colors, sorted_defined, sparkline
from ..core.curvature import FLOAT32_ROUNDING
from ..core.manifold import robust_curvature
from ..properties import (AREA_ITEMS, KIND_ITEMS, LEGEND_SWATCHES, item_description, percentile_property,
                          range_max_property, range_min_property, range_mode_property)
from .common import (LapisOperatorMixin, Progress, describe, directions, duration, load_targets, outward,
                     report_summary, report_wound_inward, report_zero_area, reusing_memory, target_objects, typed,
                     wound_inward_throughout)

#: Attribute names by kind (public interface: scripts and users rely on them).
ATTRIBUTE_NAMES = {
    "UNIFORM_MEAN": "mean_curvature_uniform",
    "MEAN": "mean_curvature",
    "GAUSSIAN": "gaussian_curvature",
}
COLOR_SUFFIX = "_color"
KIND_LABEL = {"UNIFORM_MEAN": "Uniform mean curvature", "MEAN": "Mean curvature", "GAUSSIAN": "Gaussian curvature"}


def colormap_for(kind, signed):
    """Diverging map centered on zero for signed quantities, sequential otherwise."""
    return "coolwarm" if kind == "GAUSSIAN" or (kind == "MEAN" and signed) else "viridis"


def _linear_to_srgb(c):
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(np.maximum(c, 0.0), 1 / 2.4) - 0.055)


def store_legend(scene, name, values, defined, lo, hi, colormap, presorted=None, current=None):
    """Remember what the panel's legend shows: range, color map, histogram, undefined count.

    ``presorted``: :func:`~..core.colormap.sorted_defined` of ``values, defined`` if known.
    ``current=True``: the values were just computed (no longer stale); None leaves that as it was."""
    settings = getattr(scene, "lapis", None)
    if settings is None:
        return
    if current:
        settings.legend_stale = False
    settings.legend_attribute = name
    settings.legend_min = lo
    settings.legend_max = hi
    settings.legend_colormap = colormap
    settings.legend_undefined = int((~defined).sum())
    settings.legend_histogram = sparkline(values, defined, lo, hi, presorted=presorted)
    swatches = map_colors(np.linspace(lo, hi, LEGEND_SWATCHES), None, lo, hi, colormap)
    for i, color in enumerate(_linear_to_srgb(swatches[:, :3]).tolist()):
        setattr(settings, f"legend_color_{i}", color)


def show_vertex_colors(context):
    """Switch the 3D Viewport's Solid shading to show the active color attribute."""
    space = getattr(context, "space_data", None)
    if space is not None and space.type == "VIEW_3D" and space.shading.type == "SOLID":
        space.shading.color_type = "VERTEX"


class ColorRangeMixin:
    """Color-range properties shared by the curvature operators."""

    range_mode: range_mode_property()
    percentile: percentile_property()
    range_min: range_min_property()
    range_max: range_max_property()
    use_evaluated: BoolProperty(name="With Modifiers", default=False,
                                description="Compute on the mesh with its modifiers applied (they must keep "
                                            "the vertices: their count and their numbering); the values are "
                                            "stored on the base mesh")

    def draw_range(self, layout):
        layout.prop(self, "range_mode")
        if self.range_mode == "PERCENTILE":
            layout.prop(self, "percentile")
        else:
            layout.prop(self, "range_min")
            layout.prop(self, "range_max")
        layout.prop(self, "use_evaluated")

    def publish(self, context, targets, name, results, colormap, fixed_range=None):
        """Write ``results`` [(values, defined)] per target as ``name`` and ``name_color``."""
        return publish_values(context, targets, name, results, colormap, self, fixed_range)


def range_of(ranges, values, defined, diverging, min_span=0.0, presorted=None):
    """The color range from an object with ``range_mode``, ``percentile``, ``range_min``, ``range_max``
    (the operator's own properties, or the scene settings)."""
    return color_range(values, defined, ranges.range_mode, typed(ranges.percentile),
                       (typed(ranges.range_min), typed(ranges.range_max)), diverging=diverging,
                       min_span=min_span, presorted=presorted)


#: Length dimension of each quantity (H_U is a length, H 1/length, K 1/length²).
LENGTH_POWER = {"mean_curvature_uniform": 1, "mean_curvature": -1, "gaussian_curvature": -2,
                "principal_curvature_max": -1, "principal_curvature_min": -1, "curvedness": -1}
#: Below this fraction of the mesh's own scale (its bounding-box diagonal to the power of the
#: quantity's dimension) a spread of values is rounding noise: a plane shows as flat.
NOISE_FLOOR = 1e-8


def noise_floor(name, positions):
    """The smallest color span worth showing for ``name`` on a mesh at ``positions (n,3)``."""
    power = LENGTH_POWER.get(name)
    if power is None or positions is None or len(positions) == 0:
        return 0.0
    # The mesh's scale, not its exact box: from at most ~65k vertices spread over it (the three
    # strided columns of all of them cost 5 ms at 1M, per call).
    sample = positions[::max(1, len(positions) // 65536)]
    diagonal = float(np.linalg.norm([np.ptp(sample[:, c]) for c in range(3)]))
    return NOISE_FLOOR * diagonal ** power if diagonal > 0 else 0.0


#: The largest magnitude a FLOAT attribute holds (float32); beyond it Blender would store inf.
FLOAT_ATTRIBUTE_MAX = float(np.finfo(np.float32).max)


def too_large_for_attributes(targets, results, label):
    """A refusal when any of ``results`` [(values, defined)] would not fit a FLOAT attribute
    (tiny meshes: K scales as 1/length², so coordinates of 1e-20 give 1e40), else None."""
    for data, (v, _) in zip(targets, results):
        largest = float(np.abs(v).max(initial=0.0))
        if not largest <= FLOAT_ATTRIBUTE_MAX:
            # (Lapis reads the mesh's own coordinates: an object scale changes nothing.)
            return (f"'{data.object.name}': {label} reaches {largest:.3g}, beyond the {FLOAT_ATTRIBUTE_MAX:.3g} a "
                    "float attribute holds (the mesh is tiny: enlarge the mesh itself, "
                    + directions("in Edit Mode or by scaling the object and then Object > Apply > Scale",
                                 "its vertices' coordinates, or by scaling the object and then "
                                 "bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)")
                    + "; mesh left unchanged)")
    return None


#: Quantities with a fixed meaning on a fixed scale: never rescaled.
FIXED_RANGES = {"shape_index": (-1.0, 1.0)}


def publish_values(context, targets, name, results, colormap, ranges, fixed_range=None, values=True, at=None):
    """Write ``results`` [(values, defined)] per target as ``name`` (if ``values``) and ``name_color``.
    ``at``: per target, the positions the values were computed at, if not those read.

    ``fixed_range=(lo, hi)`` overrides the color range. Returns ``(values, defined, lo, hi)``
    for the report: the values of all targets, the first target's color range (the legend shows
    its range and histogram, and counts the vertices without a value on all of them).
    """
    first = None
    fixed_range = fixed_range or FIXED_RANGES.get(name)
    for k, (data, (v, defined)) in enumerate(zip(targets, results)):
        positions = data.positions if data.positions is not None else read_positions(data.mesh)
        # One sort serves the percentile range and the legend's histogram.
        percentile = fixed_range is None and ranges.range_mode == "PERCENTILE"
        presorted = sorted_defined(v, defined) if percentile or first is None else None
        lo, hi = fixed_range or range_of(ranges, v, defined, diverging=colormap != "viridis",
                                         min_span=noise_floor(name, positions), presorted=presorted)
        if values:
            write_point_values(data, name, v)
            note_values_computed(data, [name], None if at is None else at[k])
        write_point_colors(data, name + COLOR_SUFFIX, map_colors(v, defined, lo, hi, colormap))
        if first is None:
            first = (v, defined, lo, hi)
            store_legend(context.scene, name, v, defined, lo, hi, colormap, presorted, current=values or None)
            settings = getattr(context.scene, "lapis", None)
            if settings is not None and values:  # (which meshes a later move makes it stale for)
                settings.legend_meshes = "\n".join(d.mesh.name for d in targets)
    show_vertex_colors(context)
    if len(results) > 1:
        values = np.concatenate([v for v, _ in results])
        defined = np.concatenate([d for _, d in results])
        first = (values, defined) + first[2:]
        settings = getattr(context.scene, "lapis", None)
        if settings is not None:
            settings.legend_undefined = int((~defined).sum())
    return first


def _undefined_linear():
    return map_colors(np.zeros(1), np.zeros(1, dtype=bool), 0.0, 1.0)[0, :3]


def recolor_from_settings(context):
    """Recolor the legend's attribute on the selected meshes with the scene's color range.

    What the sidebar does while the user drags the range: no recomputation, only the
    color map. Vertices without a value are recognized by their neutral gray. Only the meshes
    the legend's values were computed on: another mesh's values of the same name may have
    another color map (unsigned mean curvature is viridis, signed coolwarm).
    """
    settings = context.scene.lapis
    name = settings.legend_attribute
    if not name:
        return
    shown = legend_mesh_names(settings)
    targets = [MeshData(obj, obj.data, None, None, None, obj.mode == "EDIT") for obj in target_objects(context)
               if not shown or obj.data.name in shown]
    results, kept = [], []
    for data in targets:
        values, colors = read_point_attributes(data, [(name, "FLOAT"), (name + COLOR_SUFFIX, "FLOAT_COLOR")])
        if values is None or colors is None:
            continue
        defined = ~(colors[:, :3] == _undefined_linear().astype(np.float32)).all(axis=1)
        results.append((values.astype(np.float64), defined))
        kept.append(data)
    if kept:
        publish_values(context, kept, name, results, settings.legend_colormap or "viridis", settings, values=False)


def recompute_shown_curvature(context, targets, positions):
    """Recompute the legend's curvature (if it is one of the three kinds) at new ``positions``,
    with the vertex area it was computed with and the sidebar's color range.

    Live enhancement calls this after each α so the colors follow the mesh.
    """
    settings = context.scene.lapis
    kind = {v: k for k, v in ATTRIBUTE_NAMES.items()}.get(settings.legend_attribute)
    if kind is None:
        return
    signed = kind == "MEAN" and settings.legend_colormap == "coolwarm"
    area = (settings.legend_area or settings.area).lower()
    # On the positions as Blender stores them (float32), so the colors describe the mesh shown.
    stored = [np.asarray(P, dtype=np.float32) for P in positions]
    results = []
    for d, P in zip(targets, stored):
        X = P.astype(np.float64)
        values, defined = robust_curvature(X, d.topology, kind, area=area, signed=signed, rounding=FLOAT32_ROUNDING)
        if signed and wound_inward_throughout(d, area, X):  # (as the operator turned them)
            values = outward(values, defined)
        results.append((values, defined))
    publish_values(context, targets, ATTRIBUTE_NAMES[kind], results, colormap_for(kind, signed), settings, at=stored)


def legend_mesh_names(settings):
    """The names of the meshes the legend's values were computed on (:func:`publish_values`)."""
    return set(settings.legend_meshes.split("\n")) if settings.legend_meshes else set()


def recheck_stale_legend(context):
    """After an undo or redo in Edit Mode, which restores the edit mesh but not the scene's
    settings: the legend is stale only if its meshes are no longer where its values were
    computed (Object-Mode undo restores the flag with the rest of the scene)."""
    settings = getattr(context.scene, "lapis", None)
    if settings is None or not settings.legend_stale or context.mode != "EDIT_MESH":
        return
    name = settings.legend_attribute
    shown_on = legend_mesh_names(settings)
    objects = [obj for obj in target_objects(context)
               if obj.data.name in shown_on and obj.data.get(VALUES_POSITIONS, {}).get(name)]
    if not objects:
        return
    for obj in objects:
        if obj.active_shape_key is not None and obj.active_shape_key != obj.data.shape_keys.reference_key:
            return  # (not recorded there: leave the flag)
        obj.update_from_editmode()
        if stale_values(obj.data, [name], read_synced_positions(obj.data)):
            return
    settings.legend_stale = False


#: The legend's settings, besides its swatches.
LEGEND_SETTINGS = ("legend_attribute", "legend_min", "legend_max", "legend_colormap", "legend_undefined",
                   "legend_histogram", "legend_area", "legend_stale", "legend_meshes")


class ShownCurvature:
    """The legend and its attribute's values and colors on ``targets`` as they are now, to be
    put back exactly (a canceled live enhancement whose colors followed α)."""

    def __init__(self, context, targets):
        settings = context.scene.lapis
        names = LEGEND_SETTINGS + tuple(f"legend_color_{i}" for i in range(LEGEND_SWATCHES))
        self.legend = {key: getattr(settings, key) for key in names}
        self.legend.update({key: tuple(value) for key, value in self.legend.items() if key.startswith("legend_color_")})
        name = settings.legend_attribute
        recomputed = name in ATTRIBUTE_NAMES.values()  # (what recompute_shown_curvature rewrites)
        self.requests = [(name, "FLOAT"), (name + COLOR_SUFFIX, "FLOAT_COLOR")] if recomputed else []
        self.arrays = [read_point_attributes(data, self.requests) for data in targets]
        self.records = [values_records(data.mesh) for data in targets]

    def restore(self, context, targets):
        for data, arrays, records in zip(targets, self.arrays, self.records):
            restore_values_records(data.mesh, records)  # (stale before stays stale)
            for (name, data_type), array in zip(self.requests, arrays):
                if array is None:  # made by the recoloring: not there before
                    remove_point_attribute(data, name)
                elif data_type == "FLOAT":
                    write_point_values(data, name, array)
                else:
                    write_point_colors(data, name, array)
        settings = context.scene.lapis
        for key, value in self.legend.items():
            setattr(settings, key, value)


#: The unit of each quantity's numbers, after them in the report: lengths of the mesh's own
#: coordinates (object space: the object's scale is not applied). H_U is a length, H and the
#: principal curvatures 1/length, K 1/length² (:data:`LENGTH_POWER`); the shape index has none.
UNIT_WORDS = {1: " units (object space)", -1: " per unit (object space)", -2: " per unit² (object space)"}


def summary(values, defined, lo, hi, targets=(), name=None):
    """The report's numbers: the values' span (with the unit of the quantity ``name``) and gray
    count over all ``targets``, and the color range (of the first target, which the legend
    shows, when there are several)."""
    undefined = len(defined) - int(np.count_nonzero(defined))
    shown = values if not undefined else values[defined]
    unit = UNIT_WORDS.get(LENGTH_POWER.get(name), "")
    span = f"{shown.min():.4g} to {shown.max():.4g}{unit}" if len(shown) else "no defined values"
    whose = f" on '{targets[0].object.name}'" if len(targets) > 1 else ""
    return (f"{span}; color range {lo:.4g} to {hi:.4g}{whose}"
            + (f"; {undefined:,} {'vertex' if undefined == 1 else 'vertices'} without a value (gray)"
               if undefined else ""))


class MESH_OT_lapis_curvature(ColorRangeMixin, LapisOperatorMixin, bpy.types.Operator):
    """Compute per-vertex curvature and show it as vertex colors"""

    bl_idname = "mesh.lapis_curvature"
    bl_label = "Lapis Curvature"

    kind: EnumProperty(name="Kind", items=KIND_ITEMS, default="MEAN",
                       description="Which curvature: uniform mean H_U (a length), Laplace-Beltrami mean H "
                                   "(1/length) or Gaussian K (1/length²), stored per vertex under its own name")
    area: EnumProperty(name="Area", items=AREA_ITEMS, default="BARYCENTRIC",
                       description="Vertex area used by Laplace-Beltrami and Gaussian curvature")
    signed: BoolProperty(name="Signed", default=False,
                         description="Mean curvature only: positive where convex with respect to the outward normal")

    @classmethod
    def description(cls, context, properties):
        # One tooltip per button (Uniform Laplacian, Laplace-Beltrami, Gaussian), naming what it computes
        # (the report's name) and where it is stored.
        kind = properties.kind
        name = ATTRIBUTE_NAMES.get(kind)
        if name is None:
            return cls.__doc__
        signed = ("; with Signed, positive where convex and negative where concave"
                  if kind == "MEAN" and getattr(properties, "signed", False) else "")
        return (f"{item_description(KIND_ITEMS, kind)}{signed}. Stored per vertex as '{name}', shown as the "
                f"colors '{name}{COLOR_SUFFIX}'")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "kind")
        if self.kind != "UNIFORM_MEAN":
            layout.prop(self, "area")
        if self.kind == "MEAN":
            layout.prop(self, "signed")
        self.draw_range(layout)

    @reusing_memory
    def execute(self, context):
        start = self.clock()
        signed = self.signed and self.kind == "MEAN"
        targets = load_targets(self, context, evaluated=self.use_evaluated, orientation_matters=signed,
                               coincident=self.kind != "UNIFORM_MEAN",
                               prepare=("uniform_plan",) if self.kind == "UNIFORM_MEAN" else ("corner_plan",),
                               writes=(ATTRIBUTE_NAMES[self.kind], ATTRIBUTE_NAMES[self.kind] + COLOR_SUFFIX))
        if targets is None:
            return {"CANCELLED"}
        progress = Progress(context, len(targets), f"Lapis {KIND_LABEL[self.kind].lower()} (meshes)")
        try:
            results = []
            for data in targets:
                # bow-tie vertices and vertices of triangles with coincident vertices: undefined
                values, defined = robust_curvature(data.positions, data.topology, self.kind,
                                                   area=self.area.lower(), signed=signed,
                                                   rounding=FLOAT32_ROUNDING)  # (Blender's positions)
                if self.kind == "MEAN":
                    report_zero_area(self, data, defined, self.area.lower())
                if signed and report_wound_inward(self, data, self.area.lower()):
                    values = outward(values, defined)
                results.append((values, defined))
                progress.advance()
        finally:
            progress.end()
        too_large = too_large_for_attributes(targets, results, KIND_LABEL[self.kind])
        if too_large:
            self.report({"ERROR"}, too_large)
            return {"CANCELLED"}
        first = self.publish(context, targets, ATTRIBUTE_NAMES[self.kind], results,
                             colormap_for(self.kind, signed))
        settings = getattr(context.scene, "lapis", None)
        if settings is not None:  # (what Live Curvature Colors recomputes with)
            settings.legend_area = self.area
        took = duration(self.clock() - start)
        report_summary(self, {"INFO"}, f"{KIND_LABEL[self.kind]} of {describe(targets)} in {took}: "
                                       f"{summary(*first, targets, ATTRIBUTE_NAMES[self.kind])}")
        return {"FINISHED"}

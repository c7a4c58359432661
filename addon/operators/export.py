"""``mesh.lapis_export_values``: save the per-vertex values Lapis computed as CSV or NPY."""

import os

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..blender.mesh_io import VALUE_ATTRIBUTES, MeshData, read_point_attributes, read_positions, stale_values
from ..core.value_export import write_values_csv, write_values_npy
from .common import directions


def lapis_values(obj):
    """{name: (n,) float32} of the Lapis FLOAT POINT attributes present on ``obj``'s mesh."""
    data = MeshData(obj, obj.data, None, None, None, obj.mode == "EDIT")
    read = read_point_attributes(data, [(name, "FLOAT") for name in VALUE_ATTRIBUTES])
    return {name: values for name, values in zip(VALUE_ATTRIBUTES, read) if values is not None}


def _is_point_float(attribute):
    return attribute is not None and attribute.domain == "POINT" and attribute.data_type == "FLOAT"


class MESH_OT_lapis_export_values(bpy.types.Operator, ExportHelper):
    """Save the active mesh's curvature values (curvatures, shape index, curvedness) and positions as CSV or NPY"""

    bl_idname = "mesh.lapis_export_values"
    bl_label = "Export Curvature Values"
    bl_options = {"REGISTER"}

    filename_ext = ".csv"
    filter_glob: StringProperty(default="*.csv;*.npy", options={"HIDDEN"})
    file_format: EnumProperty(name="Format", description="How the values are written", items=(
        ("CSV", "CSV", "One table: vertex, x, y, z and one column per value"),
        ("NPY", "NPY", "One NumPy array per value: <name>.<value>.npy, plus <name>.positions.npy"),
    ), default="CSV")

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        if obj is None or obj.type != "MESH":
            cls.poll_message_set(directions("Make a mesh object active (click it)",
                                            "Make a mesh object active (view_layer.objects.active = obj)")
                                 + ": its values are exported")
            return False
        # (by name and type only: poll runs at every redraw of the legend, and reading the values
        # costs ~1 ms per 500k vertices and attribute)
        if obj.mode != "EDIT" and not any(_is_point_float(obj.data.attributes.get(name)) for name in VALUE_ATTRIBUTES):
            cls.poll_message_set("Compute a curvature first")
            return False
        return True

    def check(self, context):
        self.filename_ext = ".csv" if self.file_format == "CSV" else ".npy"
        return super().check(context)

    def execute(self, context):
        obj = context.active_object
        if obj.mode == "EDIT":
            obj.update_from_editmode()
        columns = lapis_values(obj)
        if not columns:
            self.report({"ERROR"}, f"'{obj.name}' has no curvature values yet: compute a curvature first")
            return {"CANCELLED"}
        path = bpy.path.abspath(self.filepath)
        if not os.path.basename(path) or os.path.isdir(path):
            self.report({"ERROR"}, "Choose a file name to export to "
                                   + (f"('{self.filepath}' is a folder)" if self.filepath else "(none given)"))
            return {"CANCELLED"}
        # The name's extension decides (the format menu may hold the last call's choice).
        file_format = {".csv": "CSV", ".npy": "NPY"}.get(os.path.splitext(path)[1].lower(), self.file_format)
        positions = read_positions(obj.data)
        try:
            if file_format == "CSV":
                written = write_values_csv(path, positions, columns)
            else:
                written = write_values_npy(path[:-4] if path.lower().endswith(".npy") else path, positions, columns)
        except OSError as error:
            self.report({"ERROR"}, f"Could not write {self.filepath}: {error.strerror or error}")
            return {"CANCELLED"}
        names = list(columns)
        what = names[0] if len(names) == 1 else f"{len(names)} attributes ({', '.join(names)})"
        message = (f"Wrote {what} for {len(positions):,} vertices to "
                   f"{', '.join(os.path.basename(p) for p in written)}")
        stale = stale_values(obj.data, list(columns), positions)
        if stale:  # (written all the same: the file says what the mesh holds)
            self.report({"WARNING"}, message + f"; {', '.join(stale)} {'was' if len(stale) == 1 else 'were'} computed "
                                               "at other positions than these (before the mesh last moved, or with "
                                               "modifiers or on a shape key): compute again and export again")
        else:
            self.report({"INFO"}, message)
        return {"FINISHED"}

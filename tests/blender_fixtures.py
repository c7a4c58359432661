"""Helpers for tests that need Blender (the ``bpy`` module); imported by the test_blender_* files.

Lapis is registered from this checkout once per test process; every test
starts from an empty factory scene.
"""

import os
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(REPO_ROOT, "data")
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

import addon  # noqa: E402
from addon.core.topology import MeshTopology  # noqa: E402


def ensure_registered():
    if not hasattr(bpy.types, "MESH_OT_lapis_curvature"):
        addon.register()



@pytest.fixture
def scene():
    """An empty scene with Lapis registered."""
    ensure_registered()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def add_mesh(name, V, F, select=True):
    """Link a mesh object built from ``V (n,3)`` and polygons ``F`` (list or (m,k) array); make it active."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(V, dtype=float).tolist(), [], [list(map(int, f)) for f in F])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(select)
    return obj


def set_polygons(mesh, V, corner_verts, face_sizes, calc_edges=False):
    """Give an empty ``mesh`` vertices ``V (n,3)`` and polygons of any sizes (``corner_verts``,
    ``face_sizes``), the way scripts can: Blender does not validate them."""
    sizes = np.asarray(face_sizes, dtype=np.int32)
    mesh.vertices.add(len(V))
    mesh.vertices.foreach_set("co", np.asarray(V, dtype=np.float32).reshape(-1))
    mesh.loops.add(len(corner_verts))
    mesh.loops.foreach_set("vertex_index", np.asarray(corner_verts, dtype=np.int32))
    mesh.polygons.add(len(sizes))
    mesh.polygons.foreach_set("loop_start", np.cumsum(sizes) - sizes)
    mesh.polygons.foreach_set("loop_total", sizes)
    mesh.update(calc_edges=calc_edges)


def import_mesh(filename):
    bpy.ops.wm.obj_import(filepath=os.path.join(DATA, filename))
    obj = bpy.context.selected_objects[0]
    bpy.context.view_layer.objects.active = obj
    return obj


def positions(obj):
    """(n,3) float64 positions as Blender stores them (float32)."""
    me = obj.data
    buf = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def key_positions(key):
    """(n,3) float64 positions of shape key ``key`` (float32 as stored)."""
    co = np.empty(len(key.data) * 3, dtype=np.float32)
    key.data.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def topology(obj):
    """The core's topology of ``obj``'s mesh, read independently of Lapis' mesh_io."""
    me = obj.data
    corners = np.empty(len(me.loops), dtype=np.int64)
    me.loops.foreach_get("vertex_index", corners)
    sizes = np.empty(len(me.polygons), dtype=np.int64)
    me.polygons.foreach_get("loop_total", sizes)
    return MeshTopology(len(me.vertices), corners, sizes)


def attribute(obj, name):
    """Values of a FLOAT (n,) or FLOAT_COLOR (n,4) POINT attribute."""
    attr = obj.data.attributes[name]
    assert attr.domain == "POINT"
    if attr.data_type == "FLOAT":
        out = np.empty(len(attr.data), dtype=np.float32)
        attr.data.foreach_get("value", out)
        return out
    out = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", out)
    return out.reshape(-1, 4)


def run(op, **props):
    """Call an operator the way the UI does, so it pushes an undo step."""
    return op("EXEC_DEFAULT", True, **props)


def forbid_mesh_copies(monkeypatch):
    """Make Lapis' Edit-Mode reads find new data forbidden, as in some Blender contexts: it must
    then read the edit mesh itself. Returns the list of refused copies."""
    from addon.blender import mesh_io

    refused = []

    def refuse(mesh):
        refused.append(mesh.name)
        raise AttributeError("Writing to ID classes in this context is not allowed")

    monkeypatch.setattr(mesh_io, "_copy_mesh", refuse)
    return refused

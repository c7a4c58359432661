"""Undo restores positions and attributes bit-exactly, in Object and Edit Mode.

Headless notes (the bpy module): background mode has no undo stack until
``ed.undo_push``; operators push undo steps only when called with
``('EXEC_DEFAULT', True)``, as the UI does. Blender's redo panel
("Adjust Last Operation", ``ed.undo_redo``) crashes the bpy module, so a
redo with changed properties is emulated by ``ed.undo`` + re-running, which
is what the redo panel does internally.
"""

import numpy as np
import pytest

from blender_fixtures import add_mesh, attribute, bpy, positions, run, scene, topology  # noqa: F401
from addon.core.primitives import icosphere
from addon.core.smoothing import smooth


def _sphere():
    V, F = icosphere(3)
    V = V * (1 + 0.05 * np.random.default_rng(0).standard_normal((len(V), 1)))
    obj = add_mesh("Bumpy", V, F)
    bpy.ops.ed.undo_push(message="initial")
    return obj


def _current(name="Bumpy"):
    return bpy.context.scene.objects[name]  # references go stale across undo


@pytest.mark.parametrize("op, props", [
    ("lapis_smooth", dict(method="UNIFORM")),
    ("lapis_smooth", dict(method="COTAN", iterations=4)),
    ("lapis_enhance", dict(method="UNIFORM", alpha=2.5)),
    ("lapis_enhance", dict(method="COTAN")),
])
def test_undo_restores_positions_object_mode(scene, op, props):
    obj = _sphere()
    before = positions(obj)
    assert run(getattr(bpy.ops.mesh, op), **props) == {"FINISHED"}
    assert not np.array_equal(positions(_current()), before)
    bpy.ops.ed.undo()
    np.testing.assert_array_equal(positions(_current()), before)
    bpy.ops.ed.redo()
    assert not np.array_equal(positions(_current()), before)


@pytest.mark.parametrize("kind, name", [("UNIFORM_MEAN", "mean_curvature_uniform"), ("MEAN", "mean_curvature"),
                                        ("GAUSSIAN", "gaussian_curvature")])
def test_undo_removes_curvature_attributes(scene, kind, name):
    obj = _sphere()
    run(bpy.ops.mesh.lapis_curvature, kind=kind)
    first = attribute(_current(), name).copy()
    run(bpy.ops.mesh.lapis_curvature, kind=kind, area="VORONOI")
    assert not np.array_equal(attribute(_current(), name), first) or kind == "UNIFORM_MEAN"
    bpy.ops.ed.undo()
    np.testing.assert_array_equal(attribute(_current(), name), first)
    bpy.ops.ed.undo()
    assert name not in _current().data.attributes
    assert name + "_color" not in _current().data.attributes


def test_redo_with_new_properties_starts_from_the_original(scene):
    obj = _sphere()
    original = positions(obj)
    topo = topology(obj)
    run(bpy.ops.mesh.lapis_smooth, method="UNIFORM", iterations=10)
    bpy.ops.ed.undo()  # what the redo panel does before re-running with the new value
    run(bpy.ops.mesh.lapis_smooth, method="UNIFORM", iterations=3)
    expected = smooth(original, topo, "UNIFORM", 3, 0.5)
    np.testing.assert_array_equal(positions(_current()), expected.astype(np.float32).astype(np.float64))


def test_undo_in_edit_mode(scene):
    obj = _sphere()
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.ed.undo_push(message="edit start")
    obj.update_from_editmode()
    before = positions(obj)
    assert run(bpy.ops.mesh.lapis_enhance, method="COTAN") == {"FINISHED"}
    obj = _current()
    obj.update_from_editmode()
    assert not np.array_equal(positions(obj), before)
    bpy.ops.ed.undo()
    obj = _current()
    obj.update_from_editmode()
    np.testing.assert_array_equal(positions(obj), before)
    assert run(bpy.ops.mesh.lapis_curvature, kind="GAUSSIAN") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    assert "gaussian_curvature" in _current().data.attributes

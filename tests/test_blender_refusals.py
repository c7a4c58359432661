"""Bad input through the operators: a clear error, 'CANCELLED', and the mesh exactly as it was."""

import re

import numpy as np
import pytest

from blender_fixtures import add_mesh, attribute, bpy, key_positions, positions, run, scene, topology  # noqa: F401
import addon
from addon.core.primitives import icosphere

OPERATORS = [
    ("lapis_curvature", dict(kind="UNIFORM_MEAN")),
    ("lapis_curvature", dict(kind="MEAN", area="VORONOI")),
    ("lapis_curvature", dict(kind="GAUSSIAN")),
    ("lapis_smooth", dict(method="UNIFORM")),
    ("lapis_smooth", dict(method="COTAN")),
    ("lapis_enhance", dict(method="UNIFORM")),
    ("lapis_enhance", dict(method="COTAN")),
]


def _call_expecting_error(op, props, match):
    with pytest.raises(RuntimeError, match=match):
        getattr(bpy.ops.mesh, op)(**props)


def _call_in_mode_expecting_error(mode, op, props, match):
    """:func:`_call_expecting_error` in ``mode`` ('OBJECT' or 'EDIT'), back in Object Mode after."""
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    try:
        _call_expecting_error(op, props, match)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


@pytest.mark.parametrize("op, props", OPERATORS)
def test_nan_coordinates_are_refused_with_a_count(scene, op, props):
    V, F = icosphere(2)
    V[[3, 7, 9]] = [np.nan, 0, np.inf]
    obj = add_mesh("Broken", V, F)
    before = positions(obj)
    names = set(obj.data.attributes.keys())
    _call_expecting_error(op, props, "3 vertices with NaN or infinite coordinates")
    np.testing.assert_array_equal(positions(obj), before)  # assert_array_equal treats NaN == NaN
    assert set(obj.data.attributes.keys()) == names


@pytest.mark.parametrize("op, props", OPERATORS)
def test_empty_and_faceless_meshes_are_refused(scene, op, props):
    add_mesh("Empty", np.zeros((0, 3)), [])
    _call_expecting_error(op, props, "no vertices")
    scene.objects["Empty"].select_set(False)
    loose = add_mesh("Loose", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [])
    before = positions(loose)
    _call_expecting_error(op, props, "no faces")
    np.testing.assert_array_equal(positions(loose), before)


@pytest.mark.parametrize("op, props", OPERATORS)
def test_one_bad_object_leaves_the_others_untouched(scene, op, props):
    V, F = icosphere(2)
    good = add_mesh("Good", V * (1 + 0.1 * np.sin(7 * V[:, :1])), F)
    bad_V = V.copy()
    bad_V[0] = np.nan
    add_mesh("Bad", bad_V, F)
    good.select_set(True)
    before = positions(good)
    _call_expecting_error(op, props, "'Bad'")
    np.testing.assert_array_equal(positions(good), before)
    assert "mean_curvature" not in good.data.attributes


def test_non_mesh_objects_disable_the_buttons(scene):
    empty = bpy.data.objects.new("Empty", None)
    scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty
    empty.select_set(True)
    for op, _ in OPERATORS:
        assert not getattr(bpy.ops.mesh, op).poll()


@pytest.mark.parametrize("hide", ["hide_set", "hide_viewport", "hidden collection"])
def test_a_hidden_active_object_is_left_alone(scene, hide):
    # H on the active object, then a box select of another: the hidden one stays active.
    V, F = icosphere(2)
    hidden, shown = add_mesh("Hidden", V, F), add_mesh("Shown", V + 3.0, F, select=False)
    if hide == "hide_set":
        hidden.hide_set(True)
    elif hide == "hide_viewport":
        hidden.hide_viewport = True
    else:
        scene.collection.objects.unlink(hidden)
        collection = bpy.data.collections.new("Away")
        scene.collection.children.link(collection)
        collection.objects.link(hidden)
        bpy.context.view_layer.layer_collection.children["Away"].hide_viewport = True  # its eye icon
    bpy.context.view_layer.objects.active = hidden
    shown.select_set(True)
    before = positions(hidden)
    assert run(bpy.ops.mesh.lapis_smooth, method="UNIFORM") == {"FINISHED"}
    np.testing.assert_array_equal(positions(hidden), before)
    assert not np.array_equal(positions(shown), V + 3.0)
    shown.select_set(False)
    assert not bpy.ops.mesh.lapis_smooth.poll()  # only the hidden one: nothing to act on
    # Selected, it is meant, shown or not (a script's selection, a batch run over a .blend's hidden
    # collections, a context override).
    with bpy.context.temp_override(active_object=hidden, selected_objects=[hidden]):
        assert run(bpy.ops.mesh.lapis_smooth, method="UNIFORM") == {"FINISHED"}
    assert not np.array_equal(positions(hidden), before)


def test_huge_alpha_and_iterations_stay_finite(scene, capfd):
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V * (1 + 0.1 * np.sin(5 * V[:, :1])), F)
    before = positions(obj)
    assert bpy.ops.mesh.lapis_enhance(method="COTAN", alpha=1000.0, iterations=200) == {"FINISHED"}
    after = positions(obj)
    assert np.isfinite(after).all() and not np.array_equal(after, before)


def test_a_single_triangle_is_all_boundary(scene):
    obj = add_mesh("Tri", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    before = positions(obj)
    assert bpy.ops.mesh.lapis_smooth(method="COTAN") == {"FINISHED"}
    np.testing.assert_array_equal(positions(obj), before)
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}
    assert (attribute(obj, "gaussian_curvature") == 0).all()
    assert scene.lapis.legend_undefined == 3


def test_shape_keys_use_and_change_the_basis(scene):
    V, F = icosphere(2)
    obj = add_mesh("Keyed", V * (1 + 0.1 * np.sin(5 * V[:, :1])), F)
    obj.shape_key_add(name="Basis")
    assert bpy.ops.mesh.lapis_smooth(iterations=2) == {"FINISHED"}
    basis = np.empty(len(V) * 3, dtype=np.float32)
    obj.data.shape_keys.reference_key.data.foreach_get("co", basis)
    np.testing.assert_array_equal(basis.reshape(-1, 3), positions(obj).astype(np.float32))


def test_absolute_shape_keys_are_left_alone_when_the_basis_changes(scene, capfd):
    """With Relative off each key is a whole shape (a scan sequence played by Evaluation Time):
    Blender's Edit Mode moves none of them with the basis, and Lapis neither."""
    V, F = icosphere(2)
    obj = add_mesh("Keyed", V * (1 + 0.1 * np.sin(5 * V[:, :1])), F)
    obj.shape_key_add(name="Basis")
    other = obj.shape_key_add(name="Frame 2")
    other.data.foreach_set("co", (V * 1.3).astype(np.float32).reshape(-1))
    obj.data.shape_keys.use_relative = False
    obj.active_shape_key_index = 0
    before = key_positions(other)
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_smooth(iterations=2) == {"FINISHED"}
    assert "absolute shape keys: Lapis used and changed the basis shape (the first key) only" in capfd.readouterr().out
    np.testing.assert_array_equal(key_positions(other), before)
    np.testing.assert_array_equal(key_positions(obj.data.shape_keys.reference_key), positions(obj))
    assert np.abs(positions(obj) - V * (1 + 0.1 * np.sin(5 * V[:, :1]))).max() > 1e-3


def test_register_and_unregister_twice(scene):
    for _ in range(2):
        addon.unregister()
        assert not hasattr(bpy.types, "MESH_OT_lapis_smooth")
        assert not hasattr(bpy.types.Scene, "lapis")
        addon.register()
        assert hasattr(bpy.types, "MESH_OT_lapis_smooth") and hasattr(bpy.types, "VIEW3D_PT_lapis")
    V, F = icosphere(1)
    add_mesh("Sphere", V, F)
    assert bpy.ops.mesh.lapis_curvature() == {"FINISHED"}


def test_unregister_stops_the_worker_threads(scene):
    import threading

    from addon.core import parallel

    V, F = icosphere(6)  # 41k vertices, 82k triangles: a first call prepares on several threads
    add_mesh("Sphere", V, F)
    assert bpy.ops.mesh.lapis_curvature() == {"FINISHED"}
    if parallel.THREADS > 1:
        assert any(t.name.startswith("lapis") for t in threading.enumerate())
    addon.unregister()
    assert not any(t.name.startswith("lapis") for t in threading.enumerate())
    addon.register()
    assert bpy.ops.mesh.lapis_smooth() == {"FINISHED"}  # and they start again


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
@pytest.mark.parametrize("op, props, group", [
    ("lapis_curvature", dict(kind="MEAN"), "mean_curvature"),
    ("lapis_curvature", dict(kind="GAUSSIAN"), "gaussian_curvature_color"),
    ("lapis_principal_curvatures", dict(), "curvedness"),
])
def test_a_vertex_group_with_the_attribute_name_is_refused(scene, mode, op, props, group):
    # Vertex groups and attributes share one namespace: Blender would rename the attribute
    # ("mean_curvature.001") or, in Edit Mode, not store it at all.
    V, F = icosphere(2)
    obj = add_mesh("Grouped", V, F)
    obj.vertex_groups.new(name=group)
    names = set(obj.data.attributes.keys())
    _call_in_mode_expecting_error(mode, op, props, f"vertex group named '{group}'.*rename the vertex group")
    assert set(obj.data.attributes.keys()) == names
    obj.vertex_groups.clear()  # renamed: it works
    assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
@pytest.mark.parametrize("op, props, name, data_type, domain", [
    ("lapis_curvature", dict(kind="MEAN"), "mean_curvature", "INT", "FACE"),
    ("lapis_curvature", dict(kind="MEAN"), "mean_curvature", "FLOAT", "EDGE"),
    ("lapis_curvature", dict(kind="GAUSSIAN"), "gaussian_curvature_color", "BYTE_COLOR", "CORNER"),
    ("lapis_curvature", dict(kind="UNIFORM_MEAN"), "mean_curvature_uniform_color", "FLOAT", "POINT"),
    ("lapis_principal_curvatures", dict(), "curvedness", "INT", "POINT"),
    ("lapis_curvature", dict(kind="MEAN"), "mean_curvature_color", "FLOAT2", "CORNER"),  # a UV map
])
def test_a_users_attribute_of_another_type_or_domain_under_a_lapis_name_is_refused(scene, mode, op, props, name,
                                                                                  data_type, domain):
    # Replacing it would delete the user's data (an undo brought it back, nothing said it went).
    V, F = icosphere(2)
    obj = add_mesh("Owned", V, F)
    attr = obj.data.attributes.new(name, data_type, domain)
    key, width = {"INT": ("value", 1), "FLOAT": ("value", 1), "BYTE_COLOR": ("color", 4),
                  "FLOAT2": ("vector", 2)}[data_type]
    size = len(attr.data) * width
    mine = (np.arange(size) % 7).astype(np.float32) / (7 if key == "color" else 1)
    attr.data.foreach_set(key, mine.astype(np.int32) if data_type == "INT" else mine)
    stored = np.empty(size, dtype=np.int32 if data_type == "INT" else np.float32)
    attr.data.foreach_get(key, stored)  # (bytes: what 8 bits keep of it)
    def names_now():  # (Blender 5.3's Edit Mode adds a UV map's .uv_select_* layers itself)
        return {name for name in obj.data.attributes.keys() if not name.startswith(".uv_select")}

    names = names_now()
    shown = {"INT": "Integer", "FLOAT": "Float", "BYTE_COLOR": "Byte Color", "FLOAT2": "2D Vector"}[data_type]
    _call_in_mode_expecting_error(mode, op, props,
                                  f"already has its own attribute '{name}' \\({shown}, .*rename or delete it "
                                  + re.escape(f"(obj.data.attributes.remove(obj.data.attributes['{name}']))"))
    assert names_now() == names
    attr = obj.data.attributes[name]
    assert (attr.data_type, attr.domain) == (data_type, domain)
    kept = np.empty_like(stored)
    attr.data.foreach_get(key, kept)
    np.testing.assert_array_equal(kept, stored)
    obj.data.attributes.remove(attr)  # removed: it works
    assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}


def _linked_sphere(scene, tmp_path, override=False):
    """An icosphere object linked from a library file in ``tmp_path`` (or a library override of
    it and its mesh), made active and the only one selected."""
    V, F = icosphere(2)
    source = add_mesh("Library", V, F)
    library = str(tmp_path / "library.blend")
    bpy.data.libraries.write(library, {source, source.data})
    bpy.data.objects.remove(source)
    with bpy.data.libraries.load(library, link=True) as (_, linked):
        linked.objects = ["Library"]
    obj = linked.objects[0]
    scene.collection.objects.link(obj)
    if override:
        obj = obj.override_create(remap_local_usages=True)
        obj.data.override_create(remap_local_usages=True)
        obj = bpy.data.objects["Library"] if bpy.data.objects["Library"].override_library else obj
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    return obj


def _refused_by_every_operator(obj, message):
    before, names = positions(obj), set(obj.data.attributes.keys())
    for op, props in OPERATORS + [("lapis_principal_curvatures", {}), ("lapis_enhance_repair", {}),
                                  ("lapis_enhance_live", {})]:
        assert not getattr(bpy.ops.mesh, op).poll()  # the button is grayed out, its tooltip says why
        _call_expecting_error(op, props, message)
    np.testing.assert_array_equal(positions(obj), before)
    assert set(obj.data.attributes.keys()) == names


def test_a_mesh_linked_from_a_library_is_refused(scene, tmp_path):
    # Blender's own operators refuse linked data; writes into it would be lost on save.
    obj = _linked_sphere(scene, tmp_path)
    assert obj.data.library is not None
    _refused_by_every_operator(obj, "linked from .*library.blend, which Lapis cannot change: make it local first")


def test_a_library_override_mesh_is_refused(scene, tmp_path):
    # An overridden mesh passes is_editable, but Blender ignores position writes into it and drops
    # its new attributes on save: the operators reported success and changed nothing.
    obj = _linked_sphere(scene, tmp_path, override=True)
    assert obj.data.override_library is not None and obj.data.is_editable
    _refused_by_every_operator(obj, "a library override, whose geometry Blender does not let Lapis change")


def _keyed_sphere():
    """A bumpy sphere with a Basis, 'Bulge' = Basis + (0.01, 0, 0) and 'Lift' = Bulge + (0, 0, 0.02)."""
    V, F = icosphere(2)
    V = V * (1 + 0.1 * np.sin(5 * V[:, :1]))
    obj = add_mesh("Keyed", V, F)
    basis = obj.shape_key_add(name="Basis")
    bulge = obj.shape_key_add(name="Bulge")
    bulge.data.foreach_set("co", (key_positions(basis) + [0.01, 0, 0]).astype(np.float32).reshape(-1))
    lift = obj.shape_key_add(name="Lift")
    lift.relative_key = bulge
    lift.data.foreach_set("co", (key_positions(bulge) + [0, 0, 0.02]).astype(np.float32).reshape(-1))
    return obj, key_positions(basis), topology(obj)


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_smoothing_the_basis_keeps_the_offsets_of_the_keys_relative_to_it(scene, mode, capfd):
    from addon.core import smooth

    obj, P0, t = _keyed_sphere()
    expected = smooth(P0, t, "UNIFORM", 3, 0.5)
    obj.active_shape_key_index = 0
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
    try:
        assert bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=3) == {"FINISHED"}
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    keys = obj.data.shape_keys.key_blocks
    basis, bulge, lift = (key_positions(keys[name]) for name in ("Basis", "Bulge", "Lift"))
    np.testing.assert_allclose(basis, expected, atol=1e-6)
    np.testing.assert_allclose(positions(obj), basis, atol=1e-6)
    np.testing.assert_allclose(bulge - basis, np.broadcast_to([0.01, 0, 0], P0.shape), atol=1e-6)
    np.testing.assert_allclose(lift - bulge, np.broadcast_to([0, 0, 0.02], P0.shape), atol=1e-6)
    if mode == "OBJECT":
        assert "moved the keys relative to it with it" in capfd.readouterr().out


def test_edit_mode_uses_and_changes_the_active_shape_key(scene, capfd):
    from addon.core import curvature_by_kind, smooth

    obj, P0, t = _keyed_sphere()
    keys = obj.data.shape_keys.key_blocks
    obj.active_shape_key_index = list(keys.keys()).index("Lift")
    lift0 = key_positions(keys["Lift"])
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    try:
        assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}
        assert "Lapis used shape key 'Lift', the one Edit Mode shows" in capfd.readouterr().out
        assert bpy.ops.mesh.lapis_smooth(method="COTAN", iterations=2) == {"FINISHED"}
        assert "used and changed shape key 'Lift'" in capfd.readouterr().out
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    K, defined = curvature_by_kind(lift0, t, "GAUSSIAN")
    np.testing.assert_allclose(attribute(obj, "gaussian_curvature")[defined], K[defined], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(key_positions(keys["Lift"]), smooth(lift0, t, "COTAN", 2, 0.5), atol=1e-6)
    np.testing.assert_array_equal(key_positions(keys["Basis"]), P0)  # the basis is not the shape edited
    np.testing.assert_allclose(key_positions(keys["Bulge"]) - P0, np.broadcast_to([0.01, 0, 0], P0.shape), atol=1e-6)

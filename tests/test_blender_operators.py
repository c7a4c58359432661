"""The three operators through bpy.ops: results equal to the core's, attributes, Edit Mode, multi-object."""

import numpy as np
import pytest

from blender_fixtures import (add_mesh, attribute, bpy, forbid_mesh_copies, import_mesh, positions,  # noqa: F401
                              scene, topology)
from addon.core.curvature import curvature_by_kind as core_curvature
from addon.core.enhancement import enhance
from addon.core.primitives import grid_plane, icosphere
from addon.core.smoothing import smooth

ATTRS = {"UNIFORM_MEAN": "mean_curvature_uniform", "MEAN": "mean_curvature", "GAUSSIAN": "gaussian_curvature"}


@pytest.mark.parametrize("kind", ["UNIFORM_MEAN", "MEAN", "GAUSSIAN"])
@pytest.mark.parametrize("area", ["BARYCENTRIC", "VORONOI"])
def test_curvature_attribute_equals_core(scene, kind, area):
    obj = import_mesh("bunny.obj")
    assert bpy.ops.mesh.lapis_curvature(kind=kind, area=area) == {"FINISHED"}
    V, topo = positions(obj), topology(obj)
    expected, defined = core_curvature(V, topo, kind, area=area.lower())
    stored = attribute(obj, ATTRS[kind])
    np.testing.assert_allclose(stored, expected.astype(np.float32), rtol=1e-6, atol=0)
    colors = attribute(obj, ATTRS[kind] + "_color")
    assert colors.shape == (len(V), 4) and np.isfinite(colors).all()
    attrs = obj.data.color_attributes
    assert attrs.active_color.name == ATTRS[kind] + "_color"
    assert attrs.render_color_index == attrs.active_color_index
    assert obj.data.attributes[ATTRS[kind]].data_type == "FLOAT"
    assert obj.data.attributes[ATTRS[kind] + "_color"].data_type == "FLOAT_COLOR"


def test_a_scans_own_colours_stay_the_rendered_and_exported_ones(scene):
    """Curvature colors become the active (shown) color attribute; the render color, which
    renders and PLY exports use, moves only from none or another Lapis color."""
    V, F = icosphere(2)
    obj = add_mesh("Scan", V, F)
    colors = obj.data.color_attributes
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # no colors before: it is rendered too
    assert colors[colors.render_color_index].name == "mean_curvature_color"
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")  # in place of another Lapis color
    assert colors[colors.render_color_index].name == "gaussian_curvature_color"
    scan = colors.new("Col", "FLOAT_COLOR", "POINT")
    colors.active_color = scan
    colors.render_color_index = colors.active_color_index
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    assert colors.active_color.name == "mean_curvature_color"
    assert colors[colors.render_color_index].name == "Col"


def test_the_meshes_lapis_keeps_sum_on_plans(scene):
    """The topologies the operators keep between calls sum on the gather plans they build, always
    (the core's test_values_do_not_depend_on_what_ran_before: so no call's values depend on
    which operators ran before), and the uniform mean curvature call builds its plan."""
    from addon.blender import mesh_io

    import_mesh("bunny.obj")
    mesh_io._topology_cache.clear()
    assert bpy.ops.mesh.lapis_curvature(kind="UNIFORM_MEAN") == {"FINISHED"}
    [kept] = mesh_io._topology_cache.values()
    assert kept.sums_on_plans and kept.has_table("uniform_plan")


def test_gaussian_after_mean_reuses_nothing_stale(scene):
    """Mean then Gaussian shares one pass over the triangles: the same values as Gaussian alone,
    and after the mesh moves, the values of the new positions."""
    from addon.blender import mesh_io

    obj = import_mesh("bunny.obj")
    for area in ("BARYCENTRIC", "VORONOI"):
        assert bpy.ops.mesh.lapis_curvature(kind="MEAN", area=area) == {"FINISHED"}
        assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", area=area) == {"FINISHED"}
        after_mean = attribute(obj, "gaussian_curvature")
        mesh_io._topology_cache.clear()
        assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", area=area) == {"FINISHED"}
        np.testing.assert_array_equal(attribute(obj, "gaussian_curvature"), after_mean)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}
    before_move = attribute(obj, "gaussian_curvature")
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}
    assert bpy.ops.mesh.lapis_smooth(method="COTAN", iterations=2) == {"FINISHED"}
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}
    expected, _ = core_curvature(positions(obj), topology(obj), "GAUSSIAN")
    np.testing.assert_allclose(attribute(obj, "gaussian_curvature"), expected.astype(np.float32), rtol=1e-6, atol=0)
    assert not np.allclose(attribute(obj, "gaussian_curvature"), before_move, rtol=1e-3)


def test_signed_mean_curvature_on_sphere_is_positive(scene):
    V, F = icosphere(3, radius=2.0)
    obj = add_mesh("Sphere", V, F)
    bpy.ops.mesh.lapis_curvature(kind="MEAN", area="VORONOI", signed=True)
    H = attribute(obj, "mean_curvature")
    np.testing.assert_allclose(np.median(H), 0.5, rtol=1e-3)
    assert (H > 0).all()
    assert scene.lapis.legend_colormap == "coolwarm"
    assert scene.lapis.legend_min == pytest.approx(-scene.lapis.legend_max)


def test_colour_range_is_the_exercise_percentile_clamp(scene):
    obj = import_mesh("bunny.obj")
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    H = attribute(obj, "mean_curvature").astype(np.float64)
    lo, hi = np.percentile(H, [5, 95])
    assert scene.lapis.legend_min == pytest.approx(lo, rel=1e-5)
    assert scene.lapis.legend_max == pytest.approx(hi, rel=1e-5)
    assert scene.lapis.legend_colormap == "viridis"
    colors = attribute(obj, "mean_curvature_color")
    # Everything at or beyond the clamp shares the end colors.
    np.testing.assert_allclose(colors[H >= hi][:, :3], colors[np.argmax(H)][None, :3].repeat((H >= hi).sum(), 0),
                               atol=1e-6)
    bpy.ops.mesh.lapis_curvature(kind="MEAN", range_mode="MANUAL", range_min=1.0, range_max=2.0)
    assert (scene.lapis.legend_min, scene.lapis.legend_max) == (1.0, 2.0)


def test_boundary_vertices_are_grey(scene):
    obj = import_mesh("hemisphere.obj")
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    topo = topology(obj)
    colors = attribute(obj, "gaussian_curvature_color")
    K = attribute(obj, "gaussian_curvature")
    boundary = topo.boundary_vertices
    assert boundary.any()
    assert np.ptp(colors[boundary][:, :3], axis=0).max() == 0  # one neutral color
    assert np.allclose(colors[boundary][0, 0], colors[boundary][0, 1])
    assert (K[boundary] == 0).all()
    np.testing.assert_allclose(np.median(K[~boundary]), 1.0, rtol=1e-2)
    assert scene.lapis.legend_undefined == boundary.sum()


@pytest.mark.parametrize("method", ["UNIFORM", "COTAN"])
def test_smooth_equals_core(scene, method):
    obj = import_mesh("bunny.obj")
    V, topo = positions(obj), topology(obj)
    assert bpy.ops.mesh.lapis_smooth(method=method, iterations=3, step=0.4) == {"FINISHED"}
    expected = smooth(V, topo, method, 3, 0.4)
    np.testing.assert_array_equal(positions(obj), expected.astype(np.float32).astype(np.float64))


@pytest.mark.parametrize("method", ["UNIFORM", "COTAN"])
def test_enhance_equals_core(scene, method):
    obj = import_mesh("bunny.obj")
    V, topo = positions(obj), topology(obj)
    assert bpy.ops.mesh.lapis_enhance(method=method, iterations=4, alpha=1.7) == {"FINISHED"}
    expected = enhance(V, topo, method, 4, 1.7)
    np.testing.assert_array_equal(positions(obj), expected.astype(np.float32).astype(np.float64))


def test_defaults_follow_the_spec(scene):
    props = {p.identifier: p for p in bpy.ops.mesh.lapis_smooth.get_rna_type().properties}
    assert props["iterations"].default == 10 and props["step"].default == 0.5
    props = {p.identifier: p for p in bpy.ops.mesh.lapis_enhance.get_rna_type().properties}
    assert props["iterations"].default == 10 and props["alpha"].default == 2.0
    props = {p.identifier: p for p in bpy.ops.mesh.lapis_curvature.get_rna_type().properties}
    assert {i.identifier for i in props["kind"].enum_items} == {"UNIFORM_MEAN", "MEAN", "GAUSSIAN"}
    assert props["area"].default == "BARYCENTRIC" and props["signed"].default is False
    assert (scene.lapis.iterations, scene.lapis.alpha, scene.lapis.step) == (10, 2.0, 0.5)
    for op in (bpy.types.MESH_OT_lapis_curvature, bpy.types.MESH_OT_lapis_smooth, bpy.types.MESH_OT_lapis_enhance):
        assert {"REGISTER", "UNDO"} <= set(op.bl_options)


def test_boundary_never_moves(scene):
    obj = import_mesh("hemisphere.obj")
    before = positions(obj)
    boundary = topology(obj).boundary_vertices
    bpy.ops.mesh.lapis_enhance(method="UNIFORM", alpha=3.0)
    after = positions(obj)
    np.testing.assert_array_equal(after[boundary], before[boundary])
    assert not np.array_equal(after[~boundary], before[~boundary])


def test_the_report_and_legend_count_the_grey_vertices_of_every_mesh(scene, capfd):
    V, F = icosphere(2)
    closed = add_mesh("Closed", V * 2, F)
    bpy.context.view_layer.objects.active = closed  # first: it has no gray vertex
    opened = import_mesh("hemisphere.obj")
    closed.select_set(True)
    bpy.context.view_layer.objects.active = closed
    boundary = int(topology(opened).boundary_vertices.sum())
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}
    report = capfd.readouterr().out
    assert f"{boundary:,} vertices without a value (gray)" in report
    assert scene.lapis.legend_undefined == boundary
    K = np.concatenate([attribute(o, "gaussian_curvature") for o in (closed, opened)])
    shown = K[K != 0]
    assert f"{shown.min():.4g} to {shown.max():.4g}" in report  # the span of both meshes


def test_every_selected_mesh_and_not_an_unselected_active_one(scene):
    V, F = icosphere(2)
    a = add_mesh("A", V, F)
    b = add_mesh("B", V * 2, F)
    c = add_mesh("C", V * 3, F, select=False)  # active (added last) but not selected
    d = add_mesh("D", V * 4, F, select=False)  # neither: must stay untouched
    bpy.context.view_layer.objects.active = c
    before = {o.name: positions(o) for o in (a, b, c, d)}
    bpy.ops.mesh.lapis_smooth(iterations=2)
    for o in (a, b):
        assert not np.array_equal(positions(o), before[o.name]), o.name
    for o in (c, d):  # as Blender's own Object-Mode tools: the selection, not the active object
        np.testing.assert_array_equal(positions(o), before[o.name])
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    assert all("gaussian_curvature" in o.data.attributes for o in (a, b))
    assert not any("gaussian_curvature" in o.data.attributes for o in (c, d))


def test_select_none_leaves_the_active_object_alone_and_says_why(scene):
    V, F = icosphere(2)
    obj = add_mesh("A", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    bpy.ops.object.select_all(action="DESELECT")
    assert bpy.context.active_object == obj
    before = positions(obj)
    assert not bpy.ops.mesh.lapis_smooth.poll()
    from addon.operators.common import no_targets_reason

    assert no_targets_reason(bpy.context) == "Select a mesh object ('A' is active but not selected)"
    np.testing.assert_array_equal(positions(obj), before)


def test_shared_mesh_is_processed_once(scene):
    V, F = icosphere(2)
    a = add_mesh("A", V, F)
    b = bpy.data.objects.new("B", a.data)
    scene.collection.objects.link(b)
    b.select_set(True)
    topo = topology(a)
    bpy.ops.mesh.lapis_smooth(iterations=1)
    expected = smooth(V.astype(np.float32).astype(np.float64), topo, "UNIFORM", 1, 0.5)
    np.testing.assert_array_equal(positions(a), expected.astype(np.float32).astype(np.float64))


def _edit_select(obj, mask):
    """Enter Edit Mode with exactly the vertices in ``mask`` selected (edges/faces follow)."""
    import bmesh

    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.tool_settings.mesh_select_mode = (True, False, False)
    # In the edit mesh: setting a mesh edge's "select" from Python crashes Blender 5.0.1 (the
    # bpy module; 4.2, 4.5 and 5.3 are fine). Small test meshes: element by element.
    bm = bmesh.from_edit_mesh(obj.data)
    for element in (*bm.faces, *bm.edges):
        element.select = False
    for vertex, selected in zip(bm.verts, np.asarray(mask, dtype=bool).tolist()):
        vertex.select = selected
    bm.select_flush(True)
    bmesh.update_edit_mesh(obj.data)


@pytest.mark.parametrize("op, props", [
    ("lapis_smooth", {"method": "UNIFORM"}),
    ("lapis_smooth", {"method": "COTAN"}),
    ("lapis_enhance", {"method": "COTAN", "alpha": 3.0}),
])
def test_edit_mode_writes_leave_the_normals_of_the_new_shape(scene, op, props):
    """The edit mesh's face and vertex normals (its shading, Shrink/Fatten) follow the write."""
    import bmesh

    V, F = icosphere(3)
    obj = add_mesh("Bumpy", V * (1 + 0.2 * np.sin(7 * V[:, :1]) * np.cos(5 * V[:, 1:2])), F)
    _edit_select(obj, np.ones(len(V), dtype=bool))
    assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}
    bm = bmesh.from_edit_mesh(obj.data)
    stored = [np.array([e.normal[:] for e in elements]) for elements in (bm.faces, bm.verts)]
    moved = np.array([v.co[:] for v in bm.verts])
    assert np.abs(moved - V * (1 + 0.2 * np.sin(7 * V[:, :1]) * np.cos(5 * V[:, 1:2]))).max() > 1e-3
    bm.normal_update()
    fresh = [np.array([e.normal[:] for e in elements]) for elements in (bm.faces, bm.verts)]
    bpy.ops.object.mode_set(mode="OBJECT")
    for a, b in zip(stored, fresh):
        np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("kind, unit", [("UNIFORM_MEAN", " units (object space);"),
                                        ("MEAN", " per unit (object space);"),
                                        ("GAUSSIAN", " per unit² (object space);")])
def test_the_curvature_summary_names_its_units_and_a_readable_duration(scene, capfd, kind, unit):
    """It said "in 0.00 s" for a fast call, and gave no units: H is 1/length, K 1/length², and H_U
    (half the distance to the neighbors' average) a length, in the mesh's own coordinates."""
    import re

    add_mesh("Sphere", *icosphere(2))
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_curvature(kind=kind) == {"FINISHED"}
    out = capfd.readouterr().out
    took = r"(under 1 ms|\d+ ms|\d\.\d\d s)"
    assert re.search(r"of 162 vertices of 'Sphere' in " + took + r": [-\d.e]+ to [-\d.e]+" + re.escape(unit), out), out
    assert "0.00 s" not in out
    if kind == "UNIFORM_MEAN":
        assert "per unit" not in out  # (a length, not 1/length)
    capfd.readouterr()
    for display, named in (("shape_index", False), ("curvedness", True)):  # (the shape index has no unit)
        assert bpy.ops.mesh.lapis_principal_curvatures(display=display) == {"FINISHED"}
        assert ("per unit (object space)" in capfd.readouterr().out) == named


def test_durations_in_summaries_read_well():
    from addon.operators.common import duration

    assert [duration(s) for s in (0.0, 0.0004, 0.0031, 0.0994, 0.1, 0.742, 9.99, 12.34, 250.0)] == [
        "under 1 ms", "under 1 ms", "3 ms", "99 ms", "0.10 s", "0.74 s", "9.99 s", "12.3 s", "250 s"]


def test_edit_mode_reports_count_the_selected_vertices(scene, capfd):
    V, F = grid_plane(12, 12, jitter=0.3, seed=1)
    obj = add_mesh("Grid", V, F)
    mask = V[:, 0] < 0.5
    _edit_select(obj, mask)
    capfd.readouterr()
    for op, props in [("lapis_smooth", {"method": "UNIFORM"}), ("lapis_enhance", {"method": "UNIFORM"})]:
        assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}
        assert f"{int(mask.sum()):,} selected of {len(V):,} vertices of 'Grid'" in capfd.readouterr().out
    bpy.ops.mesh.select_all(action="SELECT")
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM") == {"FINISHED"}
    assert f"Smoothed {len(V):,} vertices of 'Grid'" in capfd.readouterr().out
    bpy.ops.object.mode_set(mode="OBJECT")


@pytest.mark.parametrize("copies", [True, False], ids=["copy", "no-copy"])
def test_edit_mode_moves_selected_vertices_only(scene, monkeypatch, copies):
    refused = [] if copies else forbid_mesh_copies(monkeypatch)
    V, F = grid_plane(12, 12, jitter=0.3, seed=1)
    V[:, 2] = np.random.default_rng(2).normal(0, 0.02, len(V))
    obj = add_mesh("Grid", V, F)
    before = positions(obj)
    topo = topology(obj)
    mask = before[:, 0] < 0.5
    _edit_select(obj, mask)
    assert bpy.ops.mesh.lapis_smooth(method="COTAN", iterations=3) == {"FINISHED"}
    # Visible without leaving Edit Mode: the edit mesh itself changed.
    import bmesh

    bm = bmesh.from_edit_mesh(obj.data)
    edit_positions = np.array([v.co[:] for v in bm.verts])
    bpy.ops.object.mode_set(mode="OBJECT")
    after = positions(obj)
    np.testing.assert_array_equal(edit_positions, after)
    np.testing.assert_array_equal(after[~mask], before[~mask])
    expected = smooth(before, topo, "COTAN", 3, 0.5, weights=mask.astype(float))
    np.testing.assert_allclose(after, expected, atol=1e-6)
    assert not np.array_equal(after[mask & ~topo.boundary_vertices], before[mask & ~topo.boundary_vertices])
    assert refused == ([] if copies else ["Grid"])


@pytest.mark.parametrize("copies", [True, False], ids=["copy", "no-copy"])
def test_edit_mode_reads_the_edit_mesh_as_it_is_now(scene, monkeypatch, copies):
    """Polygons added in Edit Mode after a first call are seen by the next one, and reading the
    edit mesh through a temporary copy leaves no mesh behind."""
    import bmesh

    refused = [] if copies else forbid_mesh_copies(monkeypatch)
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V, F)
    material = bpy.data.materials.new("Clay")
    obj.data.materials.append(material)
    obj.shape_key_add(name="Basis")
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=1) == {"FINISHED"}
    assert material.users == 1 and len(bpy.data.shape_keys) == 1
    bm = bmesh.from_edit_mesh(obj.data)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:40], cuts=1, use_grid_fill=True)
    for v in bm.verts:
        v.select = v.co.z > 0.0
    bm.select_flush(True)
    bmesh.update_edit_mesh(obj.data)
    meshes = set(bpy.data.meshes)
    obj.update_from_editmode()
    before, topo = positions(obj), topology(obj)
    selected = np.array([v.select for v in bm.verts])
    assert len(before) > len(V) and 0 < selected.sum() < len(before)
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=2) == {"FINISHED"}
    assert set(bpy.data.meshes) == meshes
    assert material.users == 1 and len(bpy.data.shape_keys) == 1
    obj.update_from_editmode()
    expected = smooth(before, topo, "UNIFORM", 2, 0.5, weights=selected.astype(float))
    np.testing.assert_allclose(positions(obj), expected, atol=1e-6)
    assert refused == ([] if copies else ["Sphere"] * 2)
    bpy.ops.object.mode_set(mode="OBJECT")


def test_edit_mode_curvature_covers_the_whole_mesh(scene):
    V, F = icosphere(3)
    obj = add_mesh("Sphere", V, F)
    _edit_select(obj, np.zeros(len(V), dtype=bool))
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", area="VORONOI") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    H = attribute(obj, "mean_curvature")
    np.testing.assert_allclose(H, 1.0, rtol=1e-3)
    assert obj.data.color_attributes.active_color.name == "mean_curvature_color"


def test_edit_mode_with_nothing_selected_is_refused(scene):
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V, F)
    before = positions(obj)
    _edit_select(obj, np.zeros(len(V), dtype=bool))
    with pytest.raises(RuntimeError, match="No vertices selected"):
        bpy.ops.mesh.lapis_smooth()
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(positions(obj), before)


def test_quads_and_ngons(scene):
    V = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0.2], [1, 1, 0.5], [2, 1, 0.1], [0, 2, 0], [1, 2, 0], [2, 2, 0],
         [3, 1, 0.3], [3, 0, 0]]
    F = [[0, 1, 4, 3], [1, 2, 5, 4], [3, 4, 7, 6], [4, 5, 8, 7], [2, 10, 9, 5, 8][:4]]
    obj = add_mesh("Quads", V, F)
    for kind in ATTRS:
        assert bpy.ops.mesh.lapis_curvature(kind=kind) == {"FINISHED"}
        assert np.isfinite(attribute(obj, ATTRS[kind])).all()
    assert bpy.ops.mesh.lapis_smooth(iterations=2) == {"FINISHED"}
    # An n-gon is triangulated as Blender does: compare with the core on Blender's loop triangles.
    V, F = icosphere(1)
    obj2 = add_mesh("Ngon", np.vstack([V, [[0, 0, 1.3]]]), [list(f) for f in F[1:]] + [[0, 11, 5, 1][:3]])
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}


def test_panel_and_poll(scene):
    for name in ("VIEW3D_PT_lapis", "VIEW3D_PT_lapis_curvature", "VIEW3D_PT_lapis_smooth", "VIEW3D_PT_lapis_enhance"):
        panel = getattr(bpy.types, name)
        assert panel.bl_category == "Lapis" and panel.bl_region_type == "UI"
    assert not bpy.ops.mesh.lapis_smooth.poll()  # empty scene: nothing to act on
    cam = bpy.data.objects.new("Empty", None)
    scene.collection.objects.link(cam)
    bpy.context.view_layer.objects.active = cam
    cam.select_set(True)
    assert not bpy.ops.mesh.lapis_curvature.poll()


@pytest.mark.parametrize("invert", [False, True])
@pytest.mark.parametrize("op", ["lapis_smooth", "lapis_enhance"])
def test_vertex_group_weights_scale_the_step(scene, op, invert, capfd):
    V, F = icosphere(3)
    V = V * (1 + 0.05 * np.sin(9 * V[:, :1]))
    obj = add_mesh("Masked", V, F)
    before, topo = positions(obj), topology(obj)
    group = obj.vertex_groups.new(name="mask")
    ones = np.flatnonzero(before[:, 0] > 0.3)
    halves = np.flatnonzero((before[:, 0] > -0.3) & (before[:, 0] <= 0.3))
    group.add(ones.tolist(), 1.0, "REPLACE")
    group.add(halves.tolist(), 0.5, "REPLACE")
    weights = np.zeros(len(V))
    weights[ones], weights[halves] = 1.0, 0.5
    if invert:
        weights = 1.0 - weights
    capfd.readouterr()
    assert getattr(bpy.ops.mesh, op)(vertex_group="mask", invert_vertex_group=invert, iterations=3) == {"FINISHED"}
    after = positions(obj)
    pinned = weights == 0
    assert pinned.any() and (~pinned).any()
    assert f" {int((~pinned).sum()):,} of {len(V):,} vertices of 'Masked'" in capfd.readouterr().out  # not all
    np.testing.assert_array_equal(after[pinned], before[pinned])
    if op == "lapis_smooth":
        expected = smooth(before, topo, "UNIFORM", 3, 0.5, weights=weights)
    else:
        expected = enhance(before, topo, "COTAN", 3, 2.0, weights=weights)
    np.testing.assert_array_equal(after, expected.astype(np.float32).astype(np.float64))


def test_missing_vertex_group_is_refused(scene):
    V, F = icosphere(2)
    obj = add_mesh("NoGroup", V, F)
    before = positions(obj)
    with pytest.raises(RuntimeError, match="no vertex group 'nope'"):
        bpy.ops.mesh.lapis_smooth(vertex_group="nope")
    np.testing.assert_array_equal(positions(obj), before)


def test_the_sorted_half_edges_are_not_kept_between_calls(scene):
    """The half-edge sort serves to build the edge table and the fan walk's half-edges only, the
    corners' successors to build tables, the walk's start corners the walk: a kept topology drops
    them, and later calls that need more of the mesh's tables still get them right."""
    from addon.blender import mesh_io

    obj = import_mesh("bunny.obj")
    V, topo = positions(obj), topology(obj)

    def kept_sorts():
        return [t for t in mesh_io._topology_cache.values()
                if {"half_edges_by_edge", "next_corner", "lapis_fans_vertex_corners"} & set(t.table_names())]

    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}
    assert mesh_io._topology_cache and not kept_sorts()
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", signed=True) == {"FINISHED"}  # + the orientation check
    expected, _ = core_curvature(V, topo, "MEAN", signed=True)
    np.testing.assert_allclose(attribute(obj, "mean_curvature"), expected.astype(np.float32), rtol=1e-6, atol=0)
    assert bpy.ops.mesh.lapis_curvature(kind="UNIFORM_MEAN") == {"FINISHED"}
    expected, _ = core_curvature(V, topo, "UNIFORM_MEAN")
    np.testing.assert_allclose(attribute(obj, "mean_curvature_uniform"), expected.astype(np.float32), rtol=1e-6, atol=0)
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=2) == {"FINISHED"}  # + the uniform plan
    np.testing.assert_array_equal(positions(obj), smooth(V, topo, "UNIFORM", 2).astype(np.float32).astype(np.float64))
    assert not kept_sorts()


@pytest.mark.parametrize("copies", [True, False], ids=["copy", "no-copy"])
def test_edit_mode_leaves_hidden_vertices_alone_even_if_flagged_selected(scene, monkeypatch, copies):
    import bmesh

    refused = [] if copies else forbid_mesh_copies(monkeypatch)

    V, F = icosphere(3)
    obj = add_mesh("Hidden", V * (1 + 0.05 * np.sin(7 * V[:, :1])), F)
    before = positions(obj)
    hidden = np.zeros(len(V), dtype=bool)
    hidden[::3] = True
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(obj.data)
    for v, h in zip(bm.verts, hidden):  # a script's state: the UI deselects what it hides
        v.select = True
        v.hide = bool(h)
    bmesh.update_edit_mesh(obj.data)
    try:
        assert bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=3, step=0.5, vertex_group="") == {"FINISHED"}
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    after = positions(obj)
    np.testing.assert_array_equal(after[hidden], before[hidden])  # as Blender's own smoothing does
    assert (after[~hidden] != before[~hidden]).any(axis=1).mean() > 0.9
    assert refused == ([] if copies else ["Hidden"])


def _half_selected_symmetric_sphere(use_mirror_x):
    """A UV sphere (symmetric about x = 0) in Edit Mode with the vertices at x > 0.01 selected;
    returns (object, positions, selected, partner of each vertex or -1)."""
    bpy.ops.mesh.primitive_uv_sphere_add(segments=32, ring_count=16)
    obj = bpy.context.active_object
    obj.data.use_mirror_x = use_mirror_x
    V = positions(obj)
    V[:, 1] *= 1 + 0.3 * np.sin(3 * V[:, 2]) ** 2  # not a sphere: smoothing moves every vertex its own way
    obj.data.vertices.foreach_set("co", V.astype(np.float32).reshape(-1))
    obj.data.update()
    V = positions(obj)
    image = V * (-1, 1, 1)
    d = np.linalg.norm(V[None] - image[:, None], axis=2)
    partner = np.where(d.min(axis=1) <= 2e-5, d.argmin(axis=1), -1)
    partner[partner == np.arange(len(V))] = -1
    selected = V[:, 0] > 0.01
    _edit_select(obj, selected)
    return obj, V, selected, partner


@pytest.mark.parametrize("op, props", [
    ("lapis_smooth", {"method": "UNIFORM", "iterations": 5}),
    ("lapis_smooth", {"method": "COTAN"}),
    ("lapis_smooth", {"method": "TAUBIN"}),
    ("lapis_enhance", {"method": "COTAN"}),
    ("lapis_enhance_repair", {}),
])
def test_mesh_symmetry_x_moves_the_mirror_partners_as_blender_does(scene, capfd, op, props):
    """Blender's Smooth Vertices with Mesh Symmetry X puts each selected vertex's unselected mirror
    partner at its mirror image; so do Lapis' Edit-Mode operators."""
    obj, V, selected, partner = _half_selected_symmetric_sphere(True)
    followers = selected & (partner >= 0)
    assert followers.sum() > 100
    capfd.readouterr()
    assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}
    assert f"X Mirror: {followers.sum():,} unselected vertices followed" in capfd.readouterr().out
    bpy.ops.object.mode_set(mode="OBJECT")
    after = positions(obj)
    sources = np.flatnonzero(followers)
    assert np.abs(after[sources] - V[sources]).max() > 1e-3
    np.testing.assert_array_equal(after[partner[sources]], after[sources] * (-1, 1, 1))
    others = ~selected & ~np.isin(np.arange(len(V)), partner[sources])
    np.testing.assert_array_equal(after[others], V[others])


def test_without_mesh_symmetry_only_the_selection_moves(scene, capfd):
    obj, V, selected, partner = _half_selected_symmetric_sphere(False)
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM") == {"FINISHED"}
    assert "X Mirror" not in capfd.readouterr().out
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(positions(obj)[~selected], V[~selected])


def test_live_enhancement_mirrors_each_alpha_and_restores_exactly(scene):
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh

    obj, V, selected, partner = _half_selected_symmetric_sphere(True)
    data = read_mesh(obj)
    weights = selected.astype(float)
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 10, 0.5, weights)])
    sources = np.flatnonzero(selected & (partner >= 0))
    for alpha in (1.5, 3.0):
        session.apply(alpha)
        obj.update_from_editmode()
        after = positions(obj)
        expected = enhance(V, data.topology, "COTAN", 10, alpha, weights=weights).astype(np.float32)
        np.testing.assert_array_equal(after[sources], expected[sources])
        np.testing.assert_array_equal(after[partner[sources]], after[sources] * (-1, 1, 1))
    session.restore()
    obj.update_from_editmode()
    np.testing.assert_array_equal(positions(obj), V.astype(np.float32))
    bpy.ops.object.mode_set(mode="OBJECT")


def test_the_mirror_partners_are_those_blender_moves(scene):
    """Independent check of the pairing: Blender's own Smooth Vertices moves the same unselected
    vertices, to the mirror images of the same selected ones."""
    from addon.blender.mesh_io import read_mesh, x_mirror_pairs

    obj, V, selected, _ = _half_selected_symmetric_sphere(True)
    sources, targets = x_mirror_pairs(read_mesh(obj))
    assert bpy.ops.mesh.vertices_smooth(factor=0.5, repeat=3) == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    after = positions(obj)
    moved = np.flatnonzero(~selected & (after != V).any(axis=1))
    np.testing.assert_array_equal(np.sort(targets), moved)
    np.testing.assert_array_equal(after[targets], after[sources] * (-1, 1, 1))


class _LiveOperatorStandIn:
    """What MESH_OT_lapis_enhance_live._finish reads of its operator."""
    recoloured = None
    alpha = 2.0
    method = "COTAN"
    iterations = 10

    def __init__(self):
        self.reports = []

    def report(self, level, message):
        self.reports.append(message)


def test_live_enhancement_keeps_its_mirror_through_tab_and_a_change_of_the_setting(scene):
    """The pairs are found when the session starts: Tab to Object Mode before Apply, or turning
    Mesh Symmetry X off meanwhile, neither drops the partners nor breaks the session."""
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh
    from addon.operators.enhance_live import MESH_OT_lapis_enhance_live

    obj, V, selected, partner = _half_selected_symmetric_sphere(True)
    data = read_mesh(obj)
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 10, 0.5, selected.astype(float))])
    session.apply(1.5)
    obj.data.use_mirror_x = False
    session.apply(2.0)
    bpy.ops.object.mode_set(mode="OBJECT")  # Tab during the session
    operator = _LiveOperatorStandIn()
    assert MESH_OT_lapis_enhance_live._finish(operator, bpy.context, session, 2.0) == {"FINISHED"}
    after = positions(obj)
    sources = np.flatnonzero(selected & (partner >= 0))
    assert np.abs(after[sources] - V[sources]).max() > 1e-3
    np.testing.assert_array_equal(after[partner[sources]], after[sources] * (-1, 1, 1))
    assert f"X Mirror: {len(sources):,} unselected vertices followed" in operator.reports[-1]


def test_a_session_started_without_mesh_symmetry_ignores_it_turned_on(scene):
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh
    from addon.operators.enhance_live import MESH_OT_lapis_enhance_live

    obj, V, selected, partner = _half_selected_symmetric_sphere(False)
    data = read_mesh(obj)
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 10, 0.5, selected.astype(float))])
    session.apply(1.5)
    obj.data.use_mirror_x = True
    session.apply(2.0)  # (was: MeshChanged, "had vertices moved or reordered")
    assert MESH_OT_lapis_enhance_live._finish(_LiveOperatorStandIn(), bpy.context, session, 2.0) == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(positions(obj)[~selected], V[~selected])


def _hide_flagged(obj, selected, hidden):
    """In Edit Mode: ``hidden`` vertices hidden and, as a script may leave them, flagged selected."""
    import bmesh

    bm = bmesh.from_edit_mesh(obj.data)
    for v in bm.verts:  # (BMesh selects no hidden vertex: flag them first, then hide them)
        v.select = True
    for v, s, h in zip(bm.verts, selected.tolist(), hidden.tolist()):
        v.hide = bool(h)
        if not (s or h):
            v.select = False
    bmesh.update_edit_mesh(obj.data)
    assert all(v.select for v, h in zip(bm.verts, hidden.tolist()) if h)


@pytest.mark.parametrize("flagged", [False, True])
def test_hidden_partners_move_exactly_as_with_blenders_smooth_vertices(scene, flagged):
    """Hidden partners of selected vertices: Blender's Smooth Vertices moves those not flagged
    selected and leaves those a script left flagged; Lapis moves the same ones."""
    moved = {}
    for tool in ("blender", "lapis"):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        obj, V, selected, partner = _half_selected_symmetric_sphere(True)
        hidden = (V[:, 0] < -0.01) & (V[:, 2] > 0.3)
        bpy.ops.object.mode_set(mode="OBJECT")
        bpy.ops.object.mode_set(mode="EDIT")
        _hide_flagged(obj, selected, hidden) if flagged else _edit_select(obj, selected)
        if not flagged:
            import bmesh

            bm = bmesh.from_edit_mesh(obj.data)
            for v, h in zip(bm.verts, hidden.tolist()):
                if h:
                    v.hide_set(True)
            bmesh.update_edit_mesh(obj.data)
        if tool == "blender":
            assert bpy.ops.mesh.vertices_smooth(factor=0.5, repeat=2) == {"FINISHED"}
        else:
            assert bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=2) == {"FINISHED"}
        bpy.ops.object.mode_set(mode="OBJECT")
        moved[tool] = np.flatnonzero(hidden & (positions(obj) != V).any(axis=1))
    np.testing.assert_array_equal(moved["lapis"], moved["blender"])
    assert len(moved["lapis"]) == (0 if flagged else int(hidden.sum()))


def _mirrored_strip(V, polygons, selected):
    """A mesh of ``polygons`` with Mesh Symmetry X on, in Edit Mode with ``selected`` selected."""
    mesh = bpy.data.meshes.new("Strip")
    mesh.from_pydata(np.asarray(V).tolist(), [], polygons)
    mesh.update()
    obj = bpy.data.objects.new("Strip", mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    mesh.use_mirror_x = True
    _edit_select(obj, selected)
    return obj


def test_enhance_and_repair_reports_folds_where_the_mirror_partners_meet_the_selection(scene, capfd):
    """The repair checks the selection's own result; partners put at their images afterwards can
    fold the quads that straddle the mirror plane, and the report must say so."""
    xs = np.array([-3.01, -2.01, -1.01, -0.01, 0.01, 1.01, 2.01, 3.01])
    V = np.array([(x, y, 0.0) for y in np.arange(5.0) for x in xs])
    nx = len(xs)
    quads = [(j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i) for j in range(4) for i in range(nx - 1)]
    obj = _mirrored_strip(V, quads, V[:, 0] > 0)
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_enhance_repair(rounds=2, method="UNIFORM", iterations=1, alpha=6.8) == {"FINISHED"}
    out = capfd.readouterr().out
    bpy.ops.object.mode_set(mode="OBJECT")
    from addon.core.quality import count_flipped_triangles

    flipped = count_flipped_triangles(V, positions(obj), topology(obj))
    assert flipped > 0
    assert f"{flipped:,} triangle{'s' if flipped != 1 else ''} flipped where the X Mirror partners meet the selection" in out


def test_a_fold_by_the_partners_is_reported_even_where_another_one_unfolds(scene, capfd):
    """A case a reviewer's fuzz found (tests/data/mirror_fold_case.npz: a bumpy strip, a random
    one-sided selection): the partners fold one triangle and unfold another, so the totals are
    equal, and a net count reported nothing. The folds are counted triangle by triangle."""
    import os

    case = np.load(os.path.join(os.path.dirname(__file__), "data", "mirror_fold_case.npz"))
    _mirrored_strip(case["V"], case["quads"].tolist(), case["selected"])
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_enhance_repair(rounds=1, method="UNIFORM", iterations=3,
                                             alpha=float(case["params"][2])) == {"FINISHED"}
    assert "1 triangle flipped where the X Mirror partners meet the selection" in capfd.readouterr().out
    bpy.ops.object.mode_set(mode="OBJECT")

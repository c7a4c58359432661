"""Beyond the exercise: principal curvatures, Enhance and Repair, value export, modifiers, the panel."""

import os
import pathlib
import re

import numpy as np
import pytest

from blender_fixtures import (add_mesh, attribute, bpy, forbid_mesh_copies, import_mesh, key_positions, positions,  # noqa: F401
                              run, scene, set_polygons, topology)
from addon.core.curvature import FLOAT32_ROUNDING, gaussian_curvature, principal_curvatures
from addon.core.topology import MeshTopology
from addon.core.enhancement import enhance_and_repair
from addon.core.primitives import grid_plane, icosphere, torus, torus_curvature, uv_sphere


def test_principal_curvatures_shape_index_and_curvedness_on_a_torus(scene):
    V, F = torus(128, 48)
    obj = add_mesh("Torus", V, F)
    assert bpy.ops.mesh.lapis_principal_curvatures(area="VORONOI") == {"FINISHED"}
    P = positions(obj)
    H, K = torus_curvature(P)
    root = np.sqrt(np.maximum(H * H - K, 0))
    k1, k2 = H + root, H - root
    np.testing.assert_allclose(np.median(np.abs(attribute(obj, "principal_curvature_max") - k1)), 0, atol=2e-3)
    np.testing.assert_allclose(np.median(np.abs(attribute(obj, "principal_curvature_min") - k2)), 0, atol=2e-3)
    S = (2 / np.pi) * np.arctan((k1 + k2) / (k1 - k2))
    np.testing.assert_allclose(attribute(obj, "shape_index"), S, atol=5e-3)
    np.testing.assert_allclose(attribute(obj, "curvedness"), np.sqrt((k1 ** 2 + k2 ** 2) / 2), rtol=5e-3)
    assert obj.data.color_attributes.active_color.name == "shape_index_color"
    assert (scene.lapis.legend_min, scene.lapis.legend_max) == (-1.0, 1.0)
    # Equal to the core on the stored float32 positions.
    k1c, k2c, _ = principal_curvatures(P, topology(obj), area="voronoi")
    np.testing.assert_allclose(attribute(obj, "principal_curvature_max"), k1c.astype(np.float32), rtol=1e-6)


def test_shape_index_of_a_rotated_plane_is_flat(scene):
    # A grid rotated and applied (float32 positions): rounding noise colored as cups and caps before.
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=20, y_subdivisions=20, size=2, rotation=(0.7, 0.4, 0.2))
    bpy.ops.object.transform_apply(rotation=True)
    obj = bpy.context.object
    assert bpy.ops.mesh.lapis_principal_curvatures() == {"FINISHED"}
    assert 0 < attribute(obj, "curvedness").max() < 1e-3
    np.testing.assert_array_equal(attribute(obj, "shape_index"), 0.0)


def test_enhance_and_repair_equals_the_core(scene):
    obj = import_mesh("max_nice.obj")
    V, topo = positions(obj), topology(obj)
    assert bpy.ops.mesh.lapis_enhance_repair(rounds=2, alpha=2.0, iterations=10, repair_iterations=3) == {"FINISHED"}
    expected, log = enhance_and_repair(V, topo, 2, "COTAN", 10, 2.0, 0.5, 3, 20)
    assert [entry["kept"] for entry in log] == [True, True]
    np.testing.assert_array_equal(positions(obj), expected.astype(np.float32).astype(np.float64))


def test_enhance_and_repair_stops_and_undoes_an_unrepairable_round(scene):
    V, F = icosphere(3)
    V = V * (1 + 0.1 * np.random.default_rng(3).standard_normal((len(V), 1)))
    obj = add_mesh("Rough", V, F)
    before, topo = positions(obj), topology(obj)
    out, log = enhance_and_repair(before, topo, rounds=3, alpha=40.0, repair_iterations=0, max_extra_repair=0)
    assert log and not log[-1]["kept"] and log[-1]["flipped_after_repair"] > 0
    assert bpy.ops.mesh.lapis_enhance_repair(rounds=3, alpha=40.0, repair_iterations=0, max_extra_repair=0) \
        == {"FINISHED"}
    np.testing.assert_array_equal(positions(obj), out.astype(np.float32).astype(np.float64))
    if log[0]["kept"] is False:
        np.testing.assert_array_equal(positions(obj), before)


@pytest.mark.parametrize("file_format", ["CSV", "NPY"])
def test_export_values(scene, tmp_path, file_format):
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V, F)
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    K, H, P = attribute(obj, "gaussian_curvature"), attribute(obj, "mean_curvature"), positions(obj)
    target = tmp_path / ("values.csv" if file_format == "CSV" else "values.npy")
    assert bpy.ops.mesh.lapis_export_values(filepath=str(target), file_format=file_format) == {"FINISHED"}
    if file_format == "CSV":
        table = np.genfromtxt(target, delimiter=",", names=True)
        assert table.dtype.names == ("vertex", "x", "y", "z", "mean_curvature", "gaussian_curvature")
        np.testing.assert_allclose(table["gaussian_curvature"], K, rtol=1e-7)
        np.testing.assert_allclose(table["x"], P[:, 0], rtol=1e-7, atol=1e-9)
    else:
        np.testing.assert_array_equal(np.load(tmp_path / "values.mean_curvature.npy"), H)
        np.testing.assert_array_equal(np.load(tmp_path / "values.positions.npy"), P.astype(np.float32))
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_export_needs_values_and_a_writable_place(scene, tmp_path):
    V, F = icosphere(1)
    obj = add_mesh("Bare", V, F)
    assert not bpy.ops.mesh.lapis_export_values.poll()
    bpy.ops.mesh.lapis_curvature()
    with pytest.raises(RuntimeError, match="Could not write"):
        bpy.ops.mesh.lapis_export_values(filepath=str(tmp_path / "missing" / "v.csv"))
    assert obj.name in bpy.data.objects


def test_export_takes_the_format_from_the_name_and_refuses_a_folder(scene, tmp_path):
    V, F = icosphere(1)
    add_mesh("Ball", V, F)
    bpy.ops.mesh.lapis_curvature()
    # The format menu says NPY (as a last call may have left it), the name says CSV: one CSV file.
    assert bpy.ops.mesh.lapis_export_values(filepath=str(tmp_path / "v.csv"), file_format="NPY") == {"FINISHED"}
    assert sorted(os.listdir(tmp_path)) == ["v.csv"]
    assert np.genfromtxt(tmp_path / "v.csv", delimiter=",", names=True).dtype.names[:4] == ("vertex", "x", "y", "z")
    for folder in (str(tmp_path), str(tmp_path) + os.sep, ""):
        with pytest.raises(RuntimeError, match="Choose a file name"):
            bpy.ops.mesh.lapis_export_values(filepath=folder, file_format="NPY")
    assert sorted(os.listdir(tmp_path)) == ["v.csv"]  # nothing written beside the folder or in it


def test_exported_files_get_the_usual_permissions(scene, tmp_path):
    V, F = icosphere(1)
    add_mesh("Ball", V, F)
    bpy.ops.mesh.lapis_curvature()
    old = os.umask(0o022)
    try:
        bpy.ops.mesh.lapis_export_values(filepath=str(tmp_path / "v.npy"), file_format="NPY")
        bpy.ops.mesh.lapis_export_values(filepath=str(tmp_path / "v.csv"), file_format="CSV")
    finally:
        os.umask(old)
    modes = {name: os.stat(tmp_path / name).st_mode & 0o777 for name in os.listdir(tmp_path)}
    assert len(modes) == 3 and set(modes.values()) == {0o644}, modes  # not mkstemp's private 0600


def test_taubin_refuses_an_unstable_step_and_warns_of_a_boosting_pass_band(scene, capfd):
    V, F = icosphere(3)
    obj = add_mesh("Noisy", V * (1 + 0.03 * np.random.default_rng(5).standard_normal((len(V), 1))), F)
    before = positions(obj)
    with pytest.raises(RuntimeError, match="unstable: the finest detail grows .*mesh left unchanged"):
        bpy.ops.mesh.lapis_smooth(method="TAUBIN", iterations=50, step=1.0, pass_band=0.1)
    np.testing.assert_array_equal(positions(obj), before)
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_smooth(method="TAUBIN", iterations=50, step=0.5, pass_band=0.99) == {"FINISHED"}
    assert "pass band 0.99 with step 0.5 boosts some frequencies up to 306x over 50 iterations" in capfd.readouterr().out
    assert bpy.ops.mesh.lapis_smooth(method="TAUBIN", iterations=10, step=0.5, pass_band=0.1) == {"FINISHED"}
    assert "boosts" not in capfd.readouterr().out  # the defaults' x1.007: no warning


def test_an_implicit_solve_that_stops_early_says_what_to_change(scene, capfd, monkeypatch):
    from addon.core import implicit_smoothing

    # A CG cap of 3 iterations: no step converges (as a huge time step on a badly shaped scan).
    monkeypatch.setattr(implicit_smoothing.smooth_implicit, "__defaults__",
                        implicit_smoothing.smooth_implicit.__defaults__[:-1] + (3,))
    V, F = icosphere(3)
    add_mesh("Noisy", V * (1 + 0.05 * np.random.default_rng(2).standard_normal((len(V), 1))), F)
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=2, time_step=50.0) == {"FINISHED"}
    out = capfd.readouterr().out  # (headless: the settings as the operator's properties)
    assert ("stopped before converging: use a smaller time_step, and more iterations (solver steps) for as much "
            "smoothing") in out
    from addon.operators import common

    monkeypatch.setattr(common, "with_interface", lambda: True)  # (the redo panel's names)
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=2, time_step=50.0) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "stopped before converging: use a smaller Time Step, and more Solver Steps for as much smoothing" in out


def test_curvature_with_modifiers(scene):
    V, F = icosphere(3)
    obj = add_mesh("Sphere", V, F)
    mod = obj.modifiers.new("Scale", "DISPLACE")
    mod.strength = 1.0  # displaces along normals by the (constant) texture-less value 1 → radius 2
    mod.mid_level = 0.0
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", area="VORONOI", use_evaluated=True) == {"FINISHED"}
    np.testing.assert_allclose(np.median(attribute(obj, "mean_curvature")), 0.5, rtol=1e-3)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", area="VORONOI") == {"FINISHED"}
    np.testing.assert_allclose(np.median(attribute(obj, "mean_curvature")), 1.0, rtol=1e-3)
    obj.modifiers.new("Subdivide", "SUBSURF")
    with pytest.raises(RuntimeError, match="change the vertex count"):
        bpy.ops.mesh.lapis_curvature(kind="MEAN", use_evaluated=True)


def test_with_modifiers_refuses_modifiers_that_reorder_the_vertices(scene):
    # Build's random order keeps the vertex count at its end frame but numbers the vertices
    # anew: each value went to another vertex (K off by up to 5.5 of a 0.09-5.7 range).
    V, F = icosphere(3)
    V[:, 0] *= 3.0  # (curvature varies from vertex to vertex)
    obj = add_mesh("Stretched", V, F)
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    before = attribute(obj, "gaussian_curvature").copy()
    build = obj.modifiers.new("Build", "BUILD")
    build.frame_start, build.frame_duration, build.use_random_order, build.seed = 1, 1, True, 3
    bpy.context.scene.frame_set(10)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph).to_mesh()
    assert len(evaluated.vertices) == len(V)  # (the count alone passes)
    obj.evaluated_get(depsgraph).to_mesh_clear()
    with pytest.raises(RuntimeError, match="its modifiers renumber the vertices, or move them and change the edges"):
        bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", use_evaluated=True)
    np.testing.assert_array_equal(attribute(obj, "gaussian_curvature"), before)  # left as it was
    # Triangulate adds edges and keeps the numbering: accepted, with the base mesh's values.
    obj.select_set(False)
    V, F = uv_sphere(16, 8)
    V[:, 2] *= 2.0
    quads = add_mesh("Quads", V, F)
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    base = attribute(quads, "gaussian_curvature").copy()
    quads.modifiers.new("Triangulate", "TRIANGULATE").quad_method = "FIXED"
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", use_evaluated=True) == {"FINISHED"}
    np.testing.assert_allclose(attribute(quads, "gaussian_curvature"), base, atol=1e-5)


def test_the_vertex_order_check_of_with_modifiers_on_each_of_its_paths(scene):
    from addon.blender.mesh_io import _keeps_vertex_order, read_positions

    V, F = grid_plane(12, 12)
    V[:, 2] = np.random.default_rng(2).uniform(0.0, 0.3, len(V))  # (terrain: curvature varies)
    n = len(V)

    def mesh(V, F):
        m = bpy.data.meshes.new("m")
        m.from_pydata(np.asarray(V, dtype=float).tolist(), [], np.asarray(F).tolist())
        return m

    def keeps(other):
        return _keeps_vertex_order(base, other, read_positions(other))

    base = mesh(V, F)
    moved = V.copy()
    moved[:, 2] *= 1.5
    assert keeps(mesh(moved, F))  # a deforming modifier: the same edge table
    assert keeps(mesh(V, F[: len(F) // 2]))  # faces taken away, nothing moved: the same positions
    # Read backwards (a Sort Elements node by -x or -index): the grid's edges are the same pairs
    # under other numbers, and each value went to the mirrored vertex without a word.
    backwards = n - 1 - np.arange(n)
    assert not keeps(mesh(moved[backwards], backwards[F]))
    order = np.random.default_rng(1).permutation(n)  # any renumbering: vertex i of the new mesh is order[i]
    rank = np.argsort(order)
    assert not keeps(mesh(moved[order], rank[F]))
    assert not keeps(mesh(moved, F[::-1]))  # moved, and the edges in another order: cannot tell


def test_with_modifiers_on_a_shared_mesh_uses_the_active_objects_modifiers(scene, capfd):
    # A and B share a mesh; B, the active one, has a Cast modifier: the values were A's (the
    # first selected), and nothing said B's modifiers were left out.
    V, F = icosphere(3)
    a = add_mesh("A", V, F)
    b = bpy.data.objects.new("B", a.data)
    bpy.context.scene.collection.objects.link(b)
    cast = b.modifiers.new("Cast", "CAST")
    cast.cast_type, cast.factor = "CUBOID", 1.0
    a.select_set(True)
    b.select_set(True)
    bpy.context.view_layer.objects.active = b
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", use_evaluated=True) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "'B' shares its mesh with 'A', whose modifiers differ: the values are of 'B' with its modifiers" in out
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = b.evaluated_get(depsgraph).to_mesh()
    cube = np.empty(3 * len(evaluated.vertices), dtype=np.float32)
    evaluated.vertices.foreach_get("co", cube)
    cube = cube.reshape(-1, 3).astype(np.float64)
    b.evaluated_get(depsgraph).to_mesh_clear()
    K, _ = gaussian_curvature(cube, MeshTopology.from_triangles(len(V), F), rounding=FLOAT32_ROUNDING)
    np.testing.assert_allclose(attribute(a, "gaussian_curvature"), K, rtol=1e-4, atol=1e-4)
    bpy.context.view_layer.objects.active = a  # A's (no modifiers) when A is active
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", use_evaluated=True) == {"FINISHED"}
    K, _ = gaussian_curvature(positions(a), MeshTopology.from_triangles(len(V), F))
    np.testing.assert_allclose(attribute(a, "gaussian_curvature"), K, rtol=1e-4, atol=1e-4)
    assert "'A' shares its mesh with 'B'" in capfd.readouterr().out
    # The same modifier with the same settings on both: one shape, nothing to say; other settings: said.
    same = a.modifiers.new("Cast", "CAST")
    same.cast_type, same.factor = "CUBOID", 1.0
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", use_evaluated=True)
    assert "shares its mesh" not in capfd.readouterr().out
    same.factor = 0.5
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", use_evaluated=True)
    assert "'A' shares its mesh with 'B', whose modifiers differ" in capfd.readouterr().out


def test_with_modifiers_in_edit_mode_names_the_modifiers_edit_mode_leaves_out(scene, capfd):
    V, F = icosphere(3)
    obj = add_mesh("Sphere", V, F)
    mod = obj.modifiers.new("Grow", "DISPLACE")
    mod.strength, mod.mid_level = 1.0, 0.0
    mod.show_in_editmode = False
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", area="VORONOI", use_evaluated=True) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "has modifier 'Grow' off in Edit Mode: With Modifiers used the mesh as Edit Mode shows it" in out
    mod.show_in_editmode = True
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", area="VORONOI", use_evaluated=True) == {"FINISHED"}
    assert "off in Edit Mode" not in capfd.readouterr().out
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_allclose(np.median(attribute(obj, "mean_curvature")), 0.5, rtol=1e-3)  # radius 2


def test_with_modifiers_keeps_one_connectivity_per_mesh(scene):
    # Each call's evaluated mesh is new: its connectivity was kept under that mesh's pointer, so
    # every call built it again and added an entry (168 MB at 300k vertices) until the cache's cap.
    from addon.blender import mesh_io

    V, F = icosphere(3)
    obj = add_mesh("Sphere", V, F)
    smooth = obj.modifiers.new("Smooth", "SMOOTH")
    mesh_io._topology_cache.clear()
    kept = []
    for factor in (0.1, 0.2, 0.3, 0.4):
        smooth.factor = factor
        assert bpy.ops.mesh.lapis_curvature(kind="MEAN", use_evaluated=True) == {"FINISHED"}
        kept.append(next(iter(mesh_io._topology_cache.values())))
    assert len(mesh_io._topology_cache) == 1 and all(t is kept[0] for t in kept)  # built once, reused
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}  # the base mesh: an entry of its own
    assert len(mesh_io._topology_cache) == 2


@pytest.mark.parametrize("how", ["remove", "delete"])
def test_deleted_meshes_connectivity_is_dropped(scene, how):
    from addon.blender import mesh_io

    V, F = icosphere(3)
    mesh_io._topology_cache.clear()
    first = add_mesh("First", V, F)
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM") == {"FINISHED"}
    pointer = first.data.as_pointer()
    assert pointer in mesh_io._topology_cache
    mesh = first.data
    if how == "remove":  # a script: the object and its mesh gone
        bpy.data.objects.remove(first)
        bpy.data.meshes.remove(mesh)
    else:  # X / Delete: the mesh stays in bpy.data, an orphan without users, until the file reloads
        bpy.ops.object.delete()
        assert mesh.users == 0 and mesh.name in bpy.data.meshes
    add_mesh("Second", V, F)
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM") == {"FINISHED"}
    assert len(mesh_io._topology_cache) == 1  # only the second mesh's
    mesh_io.forget_deleted_meshes()
    assert len(mesh_io._topology_cache) == 1


def test_histogram_in_the_legend(scene):
    obj = import_mesh("bunny.obj")
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    spark = scene.lapis.legend_histogram
    assert len(spark) == 24 and set(spark) <= set("▁▂▃▄▅▆▇█") and "█" in spark
    assert obj.data.attributes["mean_curvature"]


class _Recorder:
    """Stands in for a UILayout: records what a panel draws and checks operator property names."""

    def __init__(self, log):
        self.log = log
        self.use_property_split = False

    def _child(self, *args, **kwargs):
        return _Recorder(self.log)

    row = column = box = split = _child

    def separator(self, **kwargs):
        pass

    def menu(self, idname, **kwargs):
        assert hasattr(bpy.types, idname), idname
        self.log.append(("menu", idname))

    def label(self, text="", **kwargs):
        self.log.append(("label", text))

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def prop_search(self, data, name, search_data, search_name, **kwargs):
        assert name in data.bl_rna.properties, name

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        rna = getattr(getattr(bpy.ops, module), name).get_rna_type()
        log = self.log

        class Props:
            bl_rna = rna

            def __setattr__(self, key, value):
                assert key in rna.properties, f"{idname} has no property {key}"
                log.append(("set", idname, key, value))

        self.log.append(("operator", idname))
        return Props()


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_panels_draw_every_button(scene, mode):
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V, F)
    obj.vertex_groups.new(name="mask")
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.scene.lapis.method = "UNIFORM"
    log = []
    for name in ("VIEW3D_PT_lapis", "VIEW3D_PT_lapis_curvature", "VIEW3D_PT_lapis_smooth", "VIEW3D_PT_lapis_enhance"):
        panel_type = getattr(bpy.types, name)
        assert panel_type.poll(bpy.context)
        fake = type("FakePanel", (), {"layout": _Recorder(log)})()
        panel_type.draw(fake, bpy.context)
    operators = {entry[1] for entry in log if entry[0] == "operator"}
    assert operators == {"mesh.lapis_curvature", "mesh.lapis_principal_curvatures", "mesh.lapis_smooth",
                         "mesh.lapis_enhance", "mesh.lapis_enhance_repair", "mesh.lapis_export_values",
                         "mesh.lapis_enhance_live"}
    assert ("label", "Gaussian curvature (coolwarm)") in log
    assert ("label", "162 vertices") in log  # the header counts what the buttons act on
    assert (("label", "Smooth, Enhance: selected vertices only") in log) == (mode == "EDIT")
    assert ("prop", "alpha") in log and ("prop", "iterations") in log
    assert log.count(("prop", "step")) == 2  # the Enhance panel shows the λ its buttons pass on
    # The buttons carry the sidebar's settings: iterations and alpha reach every enhancement.
    settings = bpy.context.scene.lapis
    for idname in ("mesh.lapis_enhance", "mesh.lapis_enhance_live", "mesh.lapis_enhance_repair"):
        assert ("set", idname, "alpha", settings.alpha) in log
        assert ("set", idname, "iterations", settings.iterations) in log
    assert ("set", "mesh.lapis_curvature", "kind", "GAUSSIAN") in log
    # Principal curvatures: the operator's own default area, not the sidebar's (Laplace-Beltrami's)
    assert ("set", "mesh.lapis_principal_curvatures", "area", "VORONOI") in log
    assert ("set", "mesh.lapis_principal_curvatures", "area", settings.area) not in log or settings.area == "VORONOI"
    assert ("set", "mesh.lapis_smooth", "method", "TAUBIN") in log
    # Live Enhance and Enhance and Repair take the panel's Method (not the operator's last one); the
    # Uniform and Laplace-Beltrami buttons their own. Clamp Weights shows where it acts: both panels.
    for idname in ("mesh.lapis_enhance_live", "mesh.lapis_enhance_repair"):
        assert ("set", idname, "method", "UNIFORM") in log
    assert ("set", "mesh.lapis_enhance", "method", "UNIFORM") in log and ("set", "mesh.lapis_enhance", "method", "COTAN") in log
    assert log.count(("prop", "clamp_weights")) == 2 and ("prop", "method") in log
    # Implicit smoothing's steps are solves: the button takes its own Solver Steps, not the Iterations.
    implicit = log.index(("set", "mesh.lapis_smooth", "method", "IMPLICIT"))
    assert ("set", "mesh.lapis_smooth", "iterations", settings.implicit_steps) == log[implicit + 1]
    assert settings.implicit_steps == 2 and settings.iterations == 10
    bpy.context.scene.lapis.method = "COTAN"


def test_live_enhancement_session_blends_and_restores_exactly(scene):
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh
    from addon.core.enhancement import enhance
    from addon.core.smoothing import smooth

    obj = import_mesh("bunny.obj")
    data = read_mesh(obj)
    original = positions(obj)
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 10, 0.5)])
    for alpha in (1.5, 3.0, 2.0):
        session.apply(alpha)
        expected = enhance(original, data.topology, "COTAN", 10, alpha)
        np.testing.assert_array_equal(positions(obj), expected.astype(np.float32).astype(np.float64))
    session.restore()
    np.testing.assert_array_equal(positions(obj), original)


def test_live_enhancement_restores_the_shape_keys_relative_to_the_basis_exactly(scene):
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh
    from addon.core.smoothing import smooth

    obj = import_mesh("bunny.obj")
    basis = obj.shape_key_add(name="Basis")
    bulge = obj.shape_key_add(name="Bulge")
    co = np.empty(3 * len(obj.data.vertices), dtype=np.float32)
    basis.data.foreach_get("co", co)
    bulge.data.foreach_set("co", co * np.float32(1.01) + np.float32(1e-3))
    bulge.data.foreach_get("co", co)
    bulge_before = co.copy()
    data = read_mesh(obj)
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 3, 0.5)])
    for alpha in (1.7, 3.3, 2.9):  # float32 sums of offsets would not come back bit for bit
        session.apply(alpha)
        bulge.data.foreach_get("co", co)
        after = positions(obj).astype(np.float32).reshape(-1)
        np.testing.assert_allclose(co - after, bulge_before - data.positions.astype(np.float32).reshape(-1),
                                   atol=1e-6)  # the offset from the basis is kept
    session.restore()
    bulge.data.foreach_get("co", co)
    np.testing.assert_array_equal(co, bulge_before)


def test_live_enhance_without_a_window_applies_once(scene):
    from addon.core.enhancement import enhance

    obj = import_mesh("bunny.obj")
    V, topo = positions(obj), topology(obj)
    assert bpy.ops.mesh.lapis_enhance_live(alpha=2.5, iterations=5) == {"FINISHED"}
    np.testing.assert_array_equal(positions(obj),
                                  enhance(V, topo, "COTAN", 5, 2.5).astype(np.float32).astype(np.float64))
    assert not bpy.ops.mesh.lapis_enhance_live_stop.poll()  # nothing running


def test_taubin_and_implicit_smoothing_equal_the_core(scene):
    from addon.core.implicit_smoothing import smooth_implicit
    from addon.core.taubin import smooth_taubin

    V, F = icosphere(3)
    V = V * (1 + 0.03 * np.random.default_rng(5).standard_normal((len(V), 1)))
    obj = add_mesh("Noisy", V, F)
    before, topo = positions(obj), topology(obj)
    assert bpy.ops.mesh.lapis_smooth(method="TAUBIN", taubin_laplacian="COTAN", iterations=5, step=0.5,
                                     pass_band=0.1) == {"FINISHED"}
    expected = smooth_taubin(before, topo, "COTAN", 5, 0.5, 0.1)
    np.testing.assert_array_equal(positions(obj), expected.astype(np.float32).astype(np.float64))
    obj.data.vertices.foreach_set("co", before.astype(np.float32).ravel())
    obj.data.update()
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=2, time_step=3.0,
                                     preserve_volume=True) == {"FINISHED"}
    expected, info = smooth_implicit(before, topo, 2, 3.0, None, True)
    assert info.converged and info.volume_preserved
    np.testing.assert_allclose(positions(obj), expected, atol=1e-6)
    radius = np.linalg.norm(positions(obj), axis=1)
    assert radius.std() < np.linalg.norm(before, axis=1).std() / 2  # the noise is smoothed away


def test_implicit_smoothing_counts_solver_steps_under_one_name_and_step_stays_lambda(scene, capfd):
    """"Step" (lambda), "Steps" (the implicit count) and "Time Step" stood side by side, and the
    implicit count's field in the redo panel had the tooltip of Iterations."""
    from types import SimpleNamespace

    settings = bpy.context.scene.lapis
    props = settings.bl_rna.properties
    assert props["step"].name == "Step" and "lambda" in props["step"].description
    assert props["implicit_steps"].name == "Solver Steps" and "Iterations" in props["implicit_steps"].description
    assert "Solver Step" in props["time_step"].description
    # The redo panel shows the implicit count as Solver Steps, and its tooltip (Iterations') says so.
    rna = bpy.ops.mesh.lapis_smooth.get_rna_type()
    assert "Solver Steps" in rna.properties["iterations"].description
    drawn = []

    class Layout(_Recorder):
        def prop(self, data, name, **kwargs):
            drawn.append((name, kwargs.get("text")))

    for method in ("IMPLICIT", "UNIFORM"):
        operator = SimpleNamespace(**{p.identifier: getattr(p, "default", None) for p in rna.properties})
        operator.method = method
        bpy.types.MESH_OT_lapis_smooth.draw(SimpleNamespace(layout=Layout([]), **vars(operator)), bpy.context)
    assert ("iterations", "Solver Steps") in drawn and ("iterations", "Iterations") in drawn
    add_mesh("Sphere", *icosphere(2))
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=2) == {"FINISHED"}
    assert "(implicit, 2 solver steps)" in capfd.readouterr().out


def test_implicit_smoothing_keeps_separate_parts_in_place_and_refuses_a_step_that_spreads_them(scene):
    V, F = icosphere(2)
    V = V * (1 + 0.05 * np.random.default_rng(0).standard_normal((len(V), 1)))
    n = len(V)
    obj = add_mesh("Eyes", np.vstack([V - [3.0, 0, 0], V + [3.0, 0, 0]]), np.vstack([F, F + n]))
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=2, preserve_volume=True) == {"FINISHED"}
    after = positions(obj)
    np.testing.assert_allclose(after[:n].mean(axis=0), [-3.0, 0, 0], atol=0.02)  # (was -16.7 with one rescale)
    np.testing.assert_allclose(after[n:].mean(axis=0), [3.0, 0, 0], atol=0.02)
    obj.select_set(False)
    T, TF = torus(48, 24)
    ring = add_mesh("Ring", T + 0.01 * np.random.default_rng(5).standard_normal(T.shape), TF)
    before = positions(ring)
    with pytest.raises(RuntimeError, match="'Ring': implicit smoothing went unstable at this time step: .*spread "
                                           r"out .* times .*use a smaller Time Step \(mesh left unchanged\)"):
        bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=10, time_step=1.0, preserve_volume=True)
    np.testing.assert_array_equal(positions(ring), before)


def test_reports_say_when_curvature_values_are_stale(scene, capfd):
    V, F = icosphere(2)
    add_mesh("Sphere", V * (1 + 0.05 * np.sin(7 * V[:, :1])), F)
    bpy.ops.mesh.lapis_smooth(iterations=1)
    first = capfd.readouterr().out
    assert "Smoothed 162 vertices of 'Sphere'" in first and "(uniform, 1 iteration)" in first
    assert "compute them again" not in first
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    assert not scene.lapis.legend_stale
    bpy.ops.mesh.lapis_enhance(iterations=0)  # nothing moves: nothing is stale
    out = capfd.readouterr().out
    assert "; nothing moved: 0 iterations" in out and "compute them again" not in out
    assert not scene.lapis.legend_stale
    bpy.ops.mesh.lapis_enhance(iterations=2)
    out = capfd.readouterr().out
    assert "2 iterations" in out and "still describe the mesh before this change" in out
    assert "nothing moved" not in out
    assert scene.lapis.legend_stale  # the legend says so too
    log = []
    fake = type("FakePanel", (), {"layout": _Recorder(log)})()
    bpy.types.VIEW3D_PT_lapis_curvature.draw(fake, bpy.context)
    assert ("label", "Smoothed or enhanced since: compute again") in log
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    assert not scene.lapis.legend_stale
    bpy.ops.mesh.lapis_enhance_repair(rounds=1)
    assert "compute them again" in capfd.readouterr().out and scene.lapis.legend_stale


def _export_report(tmp_path, capfd):
    capfd.readouterr()
    assert bpy.ops.mesh.lapis_export_values(filepath=str(tmp_path / "values.csv")) == {"FINISHED"}
    return capfd.readouterr().out


def test_export_warns_when_the_values_no_longer_describe_the_positions(scene, capfd, tmp_path):
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V * (1 + 0.05 * np.sin(7 * V[:, :1])), F)
    bpy.ops.ed.undo_push(message="initial")
    run(bpy.ops.mesh.lapis_curvature, kind="MEAN")
    run(bpy.ops.mesh.lapis_principal_curvatures, display="shape_index")
    out = _export_report(tmp_path, capfd)
    assert "Info: Wrote 5 attributes (" in out and " for 162 vertices to " in out and "computed before" not in out
    run(bpy.ops.mesh.lapis_smooth, iterations=1)
    out = _export_report(tmp_path, capfd)
    assert "Warning: Wrote 5 attributes" in out  # written all the same, and said
    assert ("mean_curvature, principal_curvature_max, principal_curvature_min, shape_index, curvedness were "
            "computed at other positions than these") in out
    bpy.ops.ed.undo()  # back where they were computed
    assert "computed before" not in _export_report(tmp_path, capfd)
    assert not bpy.context.scene.lapis.legend_stale  # (Object-Mode undo restores the scene too)
    obj = bpy.context.scene.objects["Sphere"]
    moved = positions(obj)
    moved[0] += 0.01  # a Blender tool moves one vertex
    obj.data.vertices.foreach_set("co", moved.astype(np.float32).reshape(-1))
    assert "mean_curvature, principal_curvature_max" in _export_report(tmp_path, capfd)
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    out = _export_report(tmp_path, capfd)
    assert "Warning" in out and "mean_curvature" not in out.split(";", 1)[1]  # the others still stale


def test_the_legend_goes_stale_only_when_a_mesh_it_shows_moves(scene):
    V, F = icosphere(2)
    a = add_mesh("A", V * (1 + 0.05 * np.sin(7 * V[:, :1])), F)
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # older values on A
    c = add_mesh("C", V * 2, F)
    bpy.ops.object.select_all(action="DESELECT")
    c.select_set(True)
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # the legend shows C's
    bpy.ops.object.select_all(action="DESELECT")
    a.select_set(True)
    bpy.ops.mesh.lapis_smooth(iterations=1)
    assert not scene.lapis.legend_stale
    c.select_set(True)
    bpy.ops.mesh.lapis_smooth(iterations=1)
    assert scene.lapis.legend_stale


def test_values_of_an_edited_shape_key_are_not_exported_as_the_basis_ones(scene, capfd, tmp_path):
    V, F = icosphere(2)
    obj = add_mesh("Keyed", V, F)
    obj.shape_key_add(name="Basis")
    smile = obj.shape_key_add(name="Smile")
    smile.data.foreach_set("co", (V * (1 + 0.2 * V[:, 2:])).astype(np.float32).reshape(-1))
    obj.active_shape_key_index = 1
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # on Smile, as Edit Mode shows it
    bpy.ops.object.mode_set(mode="OBJECT")
    assert "computed at other positions than these" in _export_report(tmp_path, capfd)  # basis positions


def test_live_colours_stay_current_through_apply_and_stale_through_cancel(scene, capfd, tmp_path):
    V, F = icosphere(3)
    obj = add_mesh("Live", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    settings = scene.lapis
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    settings.live_curvature = True
    loop = _LiveLoop()
    loop.tick(3.0)
    bpy.context.window_manager.lapis_live_alpha = 2.5  # applied before the timer shows it
    assert loop.tick(event="RET") == {"FINISHED"}
    assert "still describe the mesh before" not in loop.reports[-1][1] and not settings.legend_stale
    from addon.core.manifold import robust_curvature

    H, _ = robust_curvature(positions(obj), loop.session.targets[0].topology, "MEAN")
    np.testing.assert_allclose(attribute(obj, "mean_curvature"), H.astype(np.float32), rtol=1e-5, atol=1e-6)
    assert "computed at other positions" not in _export_report(tmp_path, capfd)
    # Stale before a session, stale after its Cancel (the colors it showed are gone again).
    bpy.ops.mesh.lapis_smooth(iterations=1)
    assert settings.legend_stale
    loop = _LiveLoop()
    loop.tick(3.0)
    assert loop.tick(event="ESC") == {"CANCELLED"}
    assert settings.legend_stale
    assert "computed at other positions than these" in _export_report(tmp_path, capfd)
    settings.live_curvature = False


def test_edit_mode_header_counts_the_edit_mesh(scene):
    import bmesh

    V, F = icosphere(2)
    obj = add_mesh("Sphere", V, F)
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(obj.data)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=1, use_grid_fill=True)
    bmesh.update_edit_mesh(obj.data)
    log = []
    fake = type("FakePanel", (), {"layout": _Recorder(log)})()
    bpy.types.VIEW3D_PT_lapis.draw(fake, bpy.context)
    assert ("label", f"{len(bm.verts):,} vertices") in log and len(bm.verts) > 162
    bpy.ops.object.mode_set(mode="OBJECT")


def test_edit_mode_undo_of_a_smoothing_makes_the_legend_current_again(scene):
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V * (1 + 0.05 * np.sin(7 * V[:, :1])), F)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.ed.undo_push(message="edit")
    run(bpy.ops.mesh.lapis_curvature, kind="MEAN")
    run(bpy.ops.mesh.lapis_smooth, iterations=2)
    assert scene.lapis.legend_stale
    bpy.ops.ed.undo()  # the smoothing: the edit mesh is back, the scene's flag is not restored
    assert not bpy.context.scene.lapis.legend_stale
    bpy.ops.ed.redo()
    assert bpy.context.scene.lapis.legend_stale
    bpy.ops.object.mode_set(mode="OBJECT")


def test_changing_the_colour_range_in_the_sidebar_recolours_at_once(scene):
    """In the GUI the message bus calls ``recolor_from_settings`` when a range setting changes;
    background mode dispatches no notifications, so the test calls it as the bus would."""
    from addon.operators.curvature import recolor_from_settings
    from addon.properties import RECOLOR_PROPERTIES

    assert set(RECOLOR_PROPERTIES) == {"range_mode", "percentile", "range_min", "range_max"}
    obj = import_mesh("hemisphere.obj")  # has a boundary: gray vertices must stay gray
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
    values = attribute(obj, "gaussian_curvature").copy()
    before = attribute(obj, "gaussian_curvature_color").copy()
    grey = np.all(before[:, :3] == before[topology(obj).boundary_vertices][0, :3], axis=1)
    scene.lapis.range_mode = "MANUAL"
    scene.lapis.range_min, scene.lapis.range_max = 0.9, 1.1
    recolor_from_settings(bpy.context)
    after = attribute(obj, "gaussian_curvature_color")
    np.testing.assert_array_equal(attribute(obj, "gaussian_curvature"), values)  # values untouched
    assert not np.array_equal(after, before)
    np.testing.assert_array_equal(after[grey], before[grey])
    assert (scene.lapis.legend_min, scene.lapis.legend_max) == (pytest.approx(0.9), pytest.approx(1.1))  # as typed
    # Same colors as computing with that range in the first place (up to the float32 values used).
    bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN", range_mode="MANUAL", range_min=0.9, range_max=1.1)
    np.testing.assert_allclose(attribute(obj, "gaussian_curvature_color"), after, atol=1e-5)


def test_the_sidebar_range_recolours_only_the_meshes_the_legend_describes(scene):
    # B holds unsigned mean curvature (viridis), A then signed (coolwarm, the legend's): with
    # both selected a range change gave B's values coolwarm colors.
    from addon.operators.curvature import recolor_from_settings

    V, F = icosphere(3)
    b = add_mesh("B", V * 2.0, F)
    bpy.ops.mesh.lapis_curvature(kind="MEAN", signed=False)
    b.select_set(False)
    a = add_mesh("A", V, F)
    bpy.ops.mesh.lapis_curvature(kind="MEAN", signed=True)
    assert scene.lapis.legend_colormap == "coolwarm"
    kept_b, kept_a = attribute(b, "mean_curvature_color").copy(), attribute(a, "mean_curvature_color").copy()
    b.select_set(True)
    scene.lapis.range_mode = "MANUAL"
    scene.lapis.range_min, scene.lapis.range_max = -0.5, 0.8
    recolor_from_settings(bpy.context)
    np.testing.assert_array_equal(attribute(b, "mean_curvature_color"), kept_b)  # not the legend's mesh
    assert not np.array_equal(attribute(a, "mean_curvature_color"), kept_a)


def test_live_curvature_follows_alpha(scene):
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh
    from addon.core.smoothing import smooth
    from addon.operators.curvature import recompute_shown_curvature

    obj = import_mesh("bunny.obj")
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    data = read_mesh(obj)
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 10, 0.5)])
    blended = session.apply(2.5)
    recompute_shown_curvature(bpy.context, session.targets, blended)
    live = attribute(obj, "mean_curvature").copy()
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # the same, computed by the operator on the written mesh
    np.testing.assert_array_equal(live, attribute(obj, "mean_curvature"))


def test_colour_range_subscription_survives_file_loads_and_unregister(scene):
    import addon
    from addon import properties

    assert properties._resubscribe_after_load in bpy.app.handlers.load_post
    addon.unregister()
    assert properties._resubscribe_after_load not in bpy.app.handlers.load_post
    addon.register()
    assert bpy.app.handlers.load_post.count(properties._resubscribe_after_load) == 1


def test_kept_connectivity_is_dropped_when_a_file_loads_but_not_on_undo(scene, monkeypatch):
    """Batch runs load file after file: the old meshes' connectivity must not stay in memory."""
    import addon
    from addon import operators
    from addon.blender import mesh_io

    returned = []
    monkeypatch.setattr(mesh_io, "return_freed_memory", lambda: returned.append(len(mesh_io._topology_cache)))

    V, F = icosphere(2)
    add_mesh("Sphere", V, F)
    bpy.ops.ed.undo_push(message="start")
    assert bpy.ops.mesh.lapis_smooth("EXEC_DEFAULT", True, iterations=1) == {"FINISHED"}
    kept = list(mesh_io._topology_cache.values())
    assert len(kept) == 1
    bpy.ops.ed.undo()
    assert bpy.ops.mesh.lapis_smooth("EXEC_DEFAULT", True, iterations=2) == {"FINISHED"}
    assert list(mesh_io._topology_cache.values()) == kept  # the same mesh after undo: reused
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert not mesh_io._topology_cache
    assert returned == [0]  # and its memory is given back to the system once it is dropped
    add_mesh("Sphere", V, F)
    bpy.ops.mesh.lapis_smooth(iterations=1)
    assert mesh_io._topology_cache
    addon.unregister()
    assert not mesh_io._topology_cache
    assert operators._forget_topologies_after_load not in bpy.app.handlers.load_post
    addon.register()
    assert bpy.app.handlers.load_post.count(operators._forget_topologies_after_load) == 1


def test_memory_kept_for_the_next_call_is_returned_when_lapis_is_idle(scene, monkeypatch):
    """After an operator the freed heap is kept for the next call; Blender's UI gives it back
    once Lapis has been idle for RETURN_MEMORY_WHEN_IDLE seconds (a timer), and disabling
    Lapis stops that timer."""
    import addon
    from addon import operators
    from addon.operators import common

    returned = []
    monkeypatch.setattr(common, "return_freed_memory", lambda: returned.append(True))
    V, F = icosphere(2)
    add_mesh("Sphere", V, F)
    assert bpy.ops.mesh.lapis_smooth(iterations=1) == {"FINISHED"}
    assert not bpy.app.timers.is_registered(common._return_memory_if_idle)  # background: kept
    monkeypatch.setattr(common, "_timers_run", lambda: True)  # as in Blender's UI
    assert bpy.ops.mesh.lapis_smooth(iterations=1) == {"FINISHED"}
    assert bpy.app.timers.is_registered(common._return_memory_if_idle)
    # Called back early (another call came in since): it asks to be called again, later.
    wait = common._return_memory_if_idle()
    assert wait is not None and 0 < wait <= common.RETURN_MEMORY_WHEN_IDLE and not returned
    monkeypatch.setattr(common, "_last_call", common._last_call - common.RETURN_MEMORY_WHEN_IDLE)
    assert common._return_memory_if_idle() is None and returned == [True]
    addon.unregister()
    assert not bpy.app.timers.is_registered(common._return_memory_if_idle)
    addon.register()
    assert operators.common is common


def test_kept_connectivity_is_rebuilt_when_the_polygons_change(scene):
    """The same corner list as four triangles, three quads, a triangle, a quad and a pentagon, then
    with a polygon turned over: each time the connectivity Lapis uses is the mesh's as it is now."""
    from addon.blender import mesh_io

    squares = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    V = np.concatenate([squares + [2.0 * k, 0.0, 0.0] for k in range(3)])
    corners = np.arange(12)
    obj = add_mesh("Strip", V, corners.reshape(4, 3))
    for sizes, corner_verts in (([3] * 4, corners), ([4] * 3, corners), ([3, 4, 5], corners),
                                ([4] * 3, np.r_[corners[:4][::-1], corners[4:]])):
        obj.data.clear_geometry()  # the same datablock, so the same cache key
        set_polygons(obj.data, V, corner_verts, sizes, calc_edges=True)
        assert bpy.ops.mesh.lapis_curvature(kind="UNIFORM_MEAN") == {"FINISHED"}
        used = mesh_io._topology_cache[obj.data.as_pointer()]
        np.testing.assert_array_equal(used.face_sizes, sizes)
        np.testing.assert_array_equal(used.corner_verts, corner_verts)
        assert used.all_triangles == (sizes == [3] * 4)
        reference = topology(obj)
        np.testing.assert_array_equal(used.edges, reference.edges)
        np.testing.assert_array_equal(used.boundary_vertices, reference.boundary_vertices)


def test_kept_connectivity_stays_within_its_budget(scene, monkeypatch):
    """Besides the mesh in use, the others within the byte budget and the count; the one used
    last is dropped last, and over the budget the others first lose the tables that only serve
    to build others."""
    from addon.blender import mesh_io

    V, F = icosphere(3)
    objects = [add_mesh(f"Sphere{i}", V + 3.0 * i, F, select=False) for i in range(6)]

    def run_on(obj):
        for other in objects:
            other.select_set(other is obj)
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.mesh.lapis_smooth(iterations=1) == {"FINISHED"}

    def kept():
        return [o.name for o in objects if o.data.as_pointer() in mesh_io._topology_cache]

    for obj in objects:
        run_on(obj)
    assert kept() == [o.name for o in objects]  # small meshes: all of them
    mesh_io.forget_topologies()
    monkeypatch.setattr(mesh_io, "_TOPOLOGY_CACHE_SIZE", 4)
    for obj in objects:
        run_on(obj)
    assert kept() == ["Sphere2", "Sphere3", "Sphere4", "Sphere5"]
    run_on(objects[2])  # reused: now the newest
    run_on(objects[0])
    assert kept() == ["Sphere0", "Sphere2", "Sphere4", "Sphere5"]
    one = mesh_io._topology_cache[objects[0].data.as_pointer()].held_bytes()
    monkeypatch.setattr(mesh_io, "_TOPOLOGY_CACHE_BYTES", int(1.5 * one))
    run_on(objects[1])
    # Over the budget, the other meshes first lose the tables that only build others (oldest
    # first); three such are still too many here, so the oldest, Sphere5, goes.
    others = list(mesh_io._topology_cache.values())[:-1]
    shed = others[0].held_bytes()
    assert kept() == ["Sphere0", "Sphere1", "Sphere2"]
    assert all(not t.has_table("lapis_fans_walk") for t in others) and shed < one
    assert mesh_io._topology_cache[objects[1].data.as_pointer()].has_table("lapis_fans_walk")  # in use
    assert len(others) * shed <= int(1.5 * one) < (len(others) + 1) * shed  # none dropped that would have fitted
    from addon.core.smoothing import smooth

    before = positions(objects[2])
    mesh_io._topology_cache[objects[2].data.as_pointer()].forget_table("uniform_plan")
    run_on(objects[2])  # its walk and plan made again
    expected = smooth(before, topology(objects[2]), "UNIFORM", 1).astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(positions(objects[2]), expected)
    before = positions(objects[0])
    run_on(objects[0])  # its fans were dropped, its plan kept: nothing is made again
    reused = mesh_io._topology_cache[objects[0].data.as_pointer()]
    assert not {"lapis_fans_half_edges", "lapis_fans_walk", "half_edges_by_edge"} & set(reused.table_names())
    expected = smooth(before, topology(objects[0]), "UNIFORM", 1).astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(positions(objects[0]), expected)
    monkeypatch.setattr(mesh_io, "_TOPOLOGY_CACHE_BYTES", 0)
    run_on(objects[3])
    assert kept() == ["Sphere3"]  # the mesh in use is always kept, but not its walk when it alone is over
    in_use = mesh_io._topology_cache[objects[3].data.as_pointer()]
    assert not in_use.has_table("lapis_fans_walk") and in_use.has_table("uniform_plan")
    from addon.core.curvature import mean_curvature

    before = positions(objects[3])
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}  # its corner plan from a new walk
    np.testing.assert_allclose(attribute(objects[3], "mean_curvature"),
                               mean_curvature(before, topology(objects[3]))[0].astype(np.float32), rtol=1e-6, atol=0)
    # One call on several meshes: the budget holds once their tables are built, not only as
    # each is read (when their tables are still small).
    mesh_io.forget_topologies()
    monkeypatch.setattr(mesh_io, "_TOPOLOGY_CACHE_BYTES", int(1.5 * one))
    for obj in objects:
        obj.select_set(True)
    assert bpy.ops.mesh.lapis_smooth(iterations=1) == {"FINISHED"}
    others = list(mesh_io._topology_cache.values())[:-1]
    sizes = [t.held_bytes() for t in others]
    assert sum(sizes) <= int(1.5 * one) < sum(sizes) + min(sizes)  # none dropped that would have fitted
    assert all(not t.has_table("lapis_fans_walk") for t in others)


def test_long_work_prints_progress_in_the_background(scene, capfd, monkeypatch):
    from addon.operators import common

    monkeypatch.setattr(common.Progress, "PRINT_EVERY", 0.0)  # every update counts as "long" here
    V, F = icosphere(2)
    add_mesh("Sphere", V, F)
    bpy.ops.mesh.lapis_smooth(method="COTAN", iterations=3)
    out = capfd.readouterr().out
    assert "Lapis cotan smoothing (iterations): 3 of 3 done" in out
    monkeypatch.setattr(common.Progress, "PRINT_EVERY", 3600.0)
    bpy.ops.mesh.lapis_smooth(method="COTAN", iterations=3)
    assert "of 3 done" not in capfd.readouterr().out  # short work stays quiet


@pytest.mark.parametrize("kind, name", [("GAUSSIAN", "gaussian_curvature"), ("MEAN", "mean_curvature")])
def test_a_flat_plane_shows_as_flat(scene, kind, name):
    from addon.core.primitives import grid_plane

    V, F = grid_plane(30, 30, jitter=0.24, seed=3)
    obj = add_mesh("Plane", V, F)
    bpy.ops.mesh.lapis_curvature(kind=kind, signed=True)
    values = attribute(obj, name)
    assert np.abs(values).max() < 1e-9  # rounding noise only
    # The color range is not stretched over the noise: every defined vertex gets the map's middle.
    from addon.operators.curvature import noise_floor

    assert noise_floor(name, V) > 1e3 * np.abs(values).max()
    assert scene.lapis.legend_max == pytest.approx(noise_floor(name, positions(obj)), rel=1e-6)
    colors = attribute(obj, name + "_color")[~topology(obj).boundary_vertices]
    assert np.ptp(colors[:, :3], axis=0).max() < 1e-3


@pytest.mark.parametrize("copies", [True, False], ids=["copy", "no-copy"])
def test_export_and_recolour_in_edit_mode(scene, tmp_path, monkeypatch, copies):
    from addon.operators.curvature import recolor_from_settings

    refused = [] if copies else forbid_mesh_copies(monkeypatch)
    V, F = icosphere(2)
    obj = add_mesh("Sphere", V * (1 + 0.1 * np.sin(5 * V[:, :1])), F)
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN") == {"FINISHED"}
    target = tmp_path / "edit.csv"
    assert bpy.ops.mesh.lapis_export_values(filepath=str(target)) == {"FINISHED"}
    scene.lapis.percentile = 25.0
    recolor_from_settings(bpy.context)
    bpy.ops.object.mode_set(mode="OBJECT")
    table = np.genfromtxt(target, delimiter=",", names=True)
    np.testing.assert_allclose(table["gaussian_curvature"], attribute(obj, "gaussian_curvature"), rtol=1e-7)
    K = attribute(obj, "gaussian_curvature").astype(np.float64)
    lo, hi = np.percentile(K, [25, 75])
    m = max(abs(lo), abs(hi))
    assert scene.lapis.legend_max == pytest.approx(m, rel=1e-5)
    assert len(refused) == (0 if copies else 3)  # curvature, export, recolor


class _LiveLoop:
    """The live operator's own methods on a plain object, driven by hand: the bpy module runs no
    modal loop (``invoke`` minus ``modal_handler_add``, then timer and key events)."""

    class Event:
        def __init__(self, type="TIMER", value="NOTHING"):
            self.type, self.value = type, value

    def __init__(self, **props):
        from addon.operators import enhance_live

        op = enhance_live.MESH_OT_lapis_enhance_live
        for name in ("_prepare", "_begin", "_finish", "_stop", "_restore", "_modal", "modal", "cancel"):
            setattr(self, name, getattr(op, name).__get__(self))
        settings = bpy.context.scene.lapis
        self.method, self.clamp_weights = props.get("method", "COTAN"), props.get("clamp_weights", False)
        self.iterations, self.alpha, self.step = settings.iterations, settings.alpha, settings.step
        self.vertex_group, self.invert_vertex_group = "", False
        self.reports = []
        assert self._begin(bpy.context)

    def report(self, level, message):
        self.reports.append((level, message))

    def tick(self, alpha=None, event="TIMER"):
        if alpha is not None:
            bpy.context.window_manager.lapis_live_alpha = alpha
        return self.modal(bpy.context, self.Event(event, "PRESS"))


def test_live_enhancement_stops_cleanly_when_undo_replaces_the_mesh(scene):
    from addon.operators.enhance_live import live_running

    V, F = icosphere(3)
    add_mesh("Live", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    bpy.ops.ed.undo_push(message="before")
    assert run(bpy.ops.mesh.lapis_smooth, method="UNIFORM", iterations=1) == {"FINISHED"}  # an undo step
    loop = _LiveLoop()
    assert loop.tick(3.0) == {"PASS_THROUGH"}
    bpy.ops.ed.undo()  # Ctrl+Z passes through the loop: the mesh it held is another one now
    assert loop.tick(4.0) == {"CANCELLED"}  # (it raised ReferenceError: the session stayed "running")
    assert not live_running()
    assert "the mesh was replaced" in loop.reports[-1][1]
    assert bpy.ops.mesh.lapis_smooth.poll()  # the other buttons are back


def _delete_vertices(obj, count=100):
    import bmesh

    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(obj.data)
        bmesh.ops.delete(bm, geom=list(bm.verts)[:count], context="VERTS")
        bmesh.update_edit_mesh(obj.data)
        return
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bmesh.ops.delete(bm, geom=list(bm.verts)[:count], context="VERTS")
    bm.to_mesh(obj.data)
    bm.free()


def _sort_vertices_randomly(obj):
    was = obj.mode
    if was != "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.sort_elements(type="RANDOMIZE", elements={"VERT"})
    if was != "EDIT":
        bpy.ops.object.mode_set(mode=was)


def _move_vertices(obj):
    if obj.mode == "EDIT":
        bpy.ops.transform.translate(value=(0.0, 0.0, 0.01))  # G Z: every selected vertex
        return
    obj.data.vertices.foreach_set("co", (positions(obj) + [0.0, 0.0, 0.01]).astype(np.float32).reshape(-1))
    obj.data.update()


@pytest.mark.parametrize("edit, event, message", [
    # Lapis' own buttons wait during a session, Blender's do not. Deleting vertices made the next
    # alpha write the cached positions onto the wrong vertices (or raise IndexError in Edit Mode,
    # leaving every Lapis button disabled); with the same counts but other positions at each index,
    # Enter or Esc wrote them over the edit (0.6 of the diagonal off after a random sort).
    (_delete_vertices, "TIMER", "gained or lost vertices, edges or faces"),
    (_sort_vertices_randomly, "ESC", "had vertices moved or reordered"),
    (_move_vertices, "RET", "had vertices moved or reordered"),
], ids=["delete", "sort", "move"])
@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_live_enhancement_stops_when_a_blender_tool_edits_the_mesh(scene, mode, edit, event, message):
    from addon.operators.enhance_live import live_running

    obj = import_mesh("bunny_3485.obj")
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
    loop = _LiveLoop()
    loop.tick(2.5)
    edit(obj)
    edited = _shown_positions(obj)
    assert loop.tick(3.0, event=event) == {"CANCELLED"}  # (a new alpha, Esc, Enter)
    assert not live_running() and bpy.ops.mesh.lapis_smooth.poll()
    assert f"'bunny_3485' {message} meanwhile" in loop.reports[-1][1]
    np.testing.assert_array_equal(_shown_positions(obj), edited)  # the edit kept, nothing written over it


def test_live_enhancement_of_a_shape_key_follows_it_through_tab(scene):
    # Started in Edit Mode on a non-basis key; after Tab the writes went into the basis (and the
    # position check then stopped the session as if the mesh had been edited).
    from addon.blender.mesh_io import read_mesh
    from addon.core.enhancement import enhance

    V, F = icosphere(3)
    obj = add_mesh("Keyed", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    basis = obj.shape_key_add(name="Basis")
    bulge = obj.shape_key_add(name="Bulge")
    bulge.data.foreach_set("co", (key_positions(basis) + [0.05, 0, 0]).astype(np.float32).reshape(-1))
    obj.active_shape_key_index = 1
    original_basis, original_bulge = key_positions(basis), key_positions(bulge)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    data = read_mesh(obj)
    loop = _LiveLoop()
    loop.tick(3.0)
    bpy.ops.object.mode_set(mode="OBJECT")  # Tab
    assert loop.tick(3.5) == {"PASS_THROUGH"}
    expected = enhance(original_bulge, data.topology, "COTAN", 10, 3.5).astype(np.float32)
    np.testing.assert_allclose(key_positions(bulge), expected, atol=1e-6)
    np.testing.assert_array_equal(key_positions(basis), original_basis)
    assert loop.tick(event="ESC") == {"CANCELLED"}
    np.testing.assert_array_equal(key_positions(bulge), original_bulge)
    np.testing.assert_array_equal(key_positions(basis), original_basis)


@pytest.mark.parametrize("start_in_edit_mode", [False, True])
def test_live_enhancement_cancel_restores_the_mesh_after_tab(scene, start_in_edit_mode):
    V, F = icosphere(3)
    obj = add_mesh("Live", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    original = positions(obj)
    if start_in_edit_mode:
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
    loop = _LiveLoop()
    loop.tick(3.0)
    bpy.ops.object.mode_set(mode="OBJECT" if start_in_edit_mode else "EDIT")  # Tab
    loop.tick(4.0)
    assert not np.array_equal(_shown_positions(obj), original)
    assert loop.tick(event="ESC") == {"CANCELLED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(positions(obj), original)


def shown(obj, name):
    """A FLOAT or FLOAT_COLOR POINT attribute as Blender shows it now (in Edit Mode, the edit
    mesh's layer: the mesh's own attribute arrays are empty there)."""
    if obj.mode != "EDIT":
        return attribute(obj, name)
    import bmesh

    bm = bmesh.from_edit_mesh(obj.data)
    layer = bm.verts.layers.float.get(name)
    if layer is not None:
        return np.array([v[layer] for v in bm.verts], dtype=np.float32)
    layer = bm.verts.layers.float_color[name]
    return np.array([tuple(v[layer]) for v in bm.verts], dtype=np.float32)


def _shown_positions(obj):
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    return positions(obj)


def test_disabling_lapis_during_a_live_enhancement_restores_the_mesh(scene):
    import addon
    from addon.operators.enhance_live import live_running

    V, F = icosphere(3)
    obj = add_mesh("Live", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    before = positions(obj)
    loop = _LiveLoop()
    loop.tick(3.0)
    assert not np.allclose(positions(obj), before)
    addon.unregister()  # Blender drops the modal handler of an unregistered operator, cancel() unsaid
    np.testing.assert_array_equal(positions(obj), before)
    assert not live_running()
    addon.register()
    assert bpy.ops.mesh.lapis_smooth.poll()  # not disabled by a session nothing drives


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_live_enhancement_cancel_restores_the_shown_curvature_and_blocks_other_buttons(scene, mode):
    """Cancel puts back the values, colors and legend computed before, bit for bit, also when
    they were computed with other options than the sidebar's (the redo panel's area and range);
    while the session runs the colors follow α with the area they were computed with."""
    obj = import_mesh("bunny.obj")
    settings = scene.lapis
    settings.area = "BARYCENTRIC"
    bpy.ops.mesh.lapis_curvature(kind="MEAN", area="VORONOI", percentile=0.0)
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
    before = shown(obj, "mean_curvature").copy(), shown(obj, "mean_curvature_color").copy()
    legend = (settings.legend_min, settings.legend_max, settings.legend_histogram, tuple(settings.legend_color_3))
    settings.live_curvature = True
    loop = _LiveLoop(clamp_weights=True)
    loop.tick(5.0)
    assert not np.allclose(shown(obj, "mean_curvature"), before[0])  # the colors follow α
    from addon.core.manifold import robust_curvature

    H, _ = robust_curvature(_shown_positions(obj), loop.session.targets[0].topology, "MEAN", area="voronoi")
    np.testing.assert_allclose(shown(obj, "mean_curvature"), H.astype(np.float32), rtol=1e-5, atol=1e-5)
    assert not bpy.ops.mesh.lapis_smooth.poll()  # whatever they did, Cancel would throw it away
    assert not bpy.ops.mesh.lapis_curvature.poll()
    assert loop.tick(event="ESC") == {"CANCELLED"}
    assert loop.reports[-1] == ({"INFO"}, "Live enhancement canceled: mesh restored")
    np.testing.assert_array_equal(shown(obj, "mean_curvature"), before[0])
    np.testing.assert_array_equal(shown(obj, "mean_curvature_color"), before[1])
    assert (settings.legend_min, settings.legend_max, settings.legend_histogram,
            tuple(settings.legend_color_3)) == legend
    assert bpy.ops.mesh.lapis_smooth.poll()
    bpy.ops.object.mode_set(mode="OBJECT")


def test_live_enhancement_honours_clamp_weights_like_enhance(scene):
    for op in (bpy.ops.mesh.lapis_enhance_live, bpy.ops.mesh.lapis_enhance_repair):
        assert "clamp_weights" in op.get_rna_type().properties.keys()
    obj = import_mesh("bunny.obj")
    original = positions(obj)

    def enhanced_by(op, **props):
        obj.data.vertices.foreach_set("co", original.astype(np.float32).reshape(-1))
        obj.data.update()
        # (every property given: Blender reuses an operator's last values for the others)
        assert op(method="COTAN", alpha=1.3, iterations=10, step=0.5, vertex_group="", **props) == {"FINISHED"}
        return positions(obj)

    clamped = enhanced_by(bpy.ops.mesh.lapis_enhance, clamp_weights=True)
    assert not np.array_equal(clamped, enhanced_by(bpy.ops.mesh.lapis_enhance))  # the bunny has obtuse slivers
    np.testing.assert_array_equal(enhanced_by(bpy.ops.mesh.lapis_enhance_live, clamp_weights=True), clamped)
    # One round with no repair iterations is one enhancement (alpha 1.3 flips nothing): the same mesh.
    np.testing.assert_array_equal(enhanced_by(bpy.ops.mesh.lapis_enhance_repair, clamp_weights=True, rounds=1,
                                      repair_iterations=0, max_extra_repair=0), clamped)


def test_a_stale_mask_name_stays_visible_so_it_can_be_cleared(scene):
    from addon.ui import draw_mask

    class Layout:
        def __init__(self, log):
            self.log = log

        def row(self, **_):
            return self

        def prop_search(self, owner, name, *_, **__):
            self.log.append(name)

        def prop(self, owner, name, **_):
            self.log.append(name)

    V, F = icosphere(1)
    add_mesh("NoGroups", V, F)
    shown = []
    draw_mask(Layout(shown), scene.lapis, bpy.context)
    assert shown == []  # nothing to pick from, nothing set: no row
    scene.lapis.vertex_group = "Deleted"  # a group removed since (every button would refuse it)
    draw_mask(Layout(shown), scene.lapis, bpy.context)
    assert shown == ["vertex_group", "invert_vertex_group"]


def test_live_enhancement_applied_after_tab_writes_where_the_mesh_is(scene):
    from addon.blender.mesh_io import read_mesh
    from addon.core.enhancement import enhance

    V, F = icosphere(3)
    obj = add_mesh("Live", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    data = read_mesh(obj)
    expected = enhance(data.positions, data.topology, "COTAN", 10, 3.5).astype(np.float32)
    loop = _LiveLoop()
    loop.tick(2.0)
    bpy.ops.object.mode_set(mode="EDIT")  # Tab, then Enter with α changed and no update since
    bpy.context.window_manager.lapis_live_alpha = 3.5
    assert loop.tick(event="RET") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_allclose(positions(obj), expected, atol=1e-6)
    assert bpy.context.scene.lapis.alpha == pytest.approx(3.5)  # the next Enhance starts there


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_live_enhancement_applied_at_alpha_one_before_an_update_restores_the_shape(scene, mode):
    """Apply with an α not shown yet writes every vertex smoothing moved, not only those whose
    result differs from the positions read: α = 1 is the original, while the mesh holds α = 3."""
    V, F = icosphere(3)
    obj = add_mesh("Live", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    original = positions(obj)
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
    loop = _LiveLoop()
    loop.tick(3.0)
    bpy.context.window_manager.lapis_live_alpha = 1.0
    assert loop.tick(event="RET") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(positions(obj), original)


def test_live_alpha_lives_on_the_window_manager_and_leaves_the_scene_alone_until_apply(scene):
    """Dragging a Scene property adds an undo step holding that α's mesh (Ctrl+Z after Cancel
    brought an enhanced mesh back): the live α is a window-manager property, which Blender's
    undo does not record. The panel shows it in the session, and the scene's α otherwise."""
    V, F = icosphere(3)
    obj = add_mesh("Live", V * (1 + 0.05 * np.sin(9 * V[:, :1])), F)
    original = positions(obj)
    settings = bpy.context.scene.lapis
    settings.alpha = 2.0
    loop = _LiveLoop()
    assert bpy.context.window_manager.lapis_live_alpha == pytest.approx(2.0)  # starts from the scene's
    log = []
    fake = type("FakePanel", (), {"layout": _Recorder(log)})()
    bpy.types.VIEW3D_PT_lapis_enhance.draw(fake, bpy.context)
    assert ("prop", "lapis_live_alpha") in log and ("prop", "alpha") not in log
    # Only what acts on the session: any other setting edited would add an undo step
    assert {entry[1] for entry in log if entry[0] == "prop"} == {"lapis_live_alpha"}
    # The Curvature and Smooth panels are grayed out: their settings are Scene properties too.
    for name in ("VIEW3D_PT_lapis_curvature", "VIEW3D_PT_lapis_smooth"):
        panel = type("FakePanel", (), {"layout": _Recorder([])})()
        getattr(bpy.types, name).draw(panel, bpy.context)
        assert panel.layout.enabled is False, name
    for alpha in (2.5, 3.0):
        loop.tick(alpha)
    assert settings.alpha == pytest.approx(2.0)
    assert not np.array_equal(positions(obj), original)
    loop.tick(event="ESC")
    np.testing.assert_array_equal(positions(obj), original)
    assert settings.alpha == pytest.approx(2.0)  # canceled: the scene keeps its α
    log.clear()
    bpy.types.VIEW3D_PT_lapis_enhance.draw(fake, bpy.context)
    assert ("prop", "alpha") in log and ("prop", "lapis_live_alpha") not in log


def test_the_lapis_menu_in_the_object_and_mesh_menus_lists_every_operator(scene):
    """F3 searches menus: an operator in no menu is found only with Developer Extras on."""
    import addon
    from addon.ui import PARENT_MENUS, draw_menu_entry

    add_mesh("Sphere", *icosphere(2))
    for name in PARENT_MENUS:
        assert draw_menu_entry in getattr(bpy.types, name)._dyn_ui_initialize()
    log = []
    bpy.types.VIEW3D_MT_lapis.draw(type("FakeMenu", (), {"layout": _Recorder(log)})(), bpy.context)
    operators = {entry[1] for entry in log if entry[0] == "operator"}
    assert operators == {"mesh.lapis_curvature", "mesh.lapis_principal_curvatures", "mesh.lapis_export_values",
                         "mesh.lapis_smooth", "mesh.lapis_enhance", "mesh.lapis_enhance_live",
                         "mesh.lapis_enhance_repair"}
    settings = {(entry[1], entry[2], entry[3]) for entry in log if entry[0] == "set"}
    for kind in ("UNIFORM_MEAN", "MEAN", "GAUSSIAN"):
        assert ("mesh.lapis_curvature", "kind", kind) in settings
    for method in ("UNIFORM", "COTAN", "TAUBIN", "IMPLICIT"):
        assert ("mesh.lapis_smooth", "method", method) in settings
    # Every entry carries the sidebar's settings, as its buttons do: left unset, a property takes the
    # operator's last-used value (2 iterations after an Implicit call, another mesh's mask).
    sidebar = bpy.context.scene.lapis
    assert ("mesh.lapis_smooth", "iterations", sidebar.implicit_steps) in settings  # (Implicit: its steps)
    assert ("mesh.lapis_smooth", "iterations", sidebar.iterations) in settings
    assert ("mesh.lapis_enhance", "alpha", sidebar.alpha) in settings
    assert ("mesh.lapis_smooth", "vertex_group", sidebar.vertex_group) in settings
    assert ("mesh.lapis_curvature", "percentile", sidebar.percentile) in settings
    assert ("mesh.lapis_principal_curvatures", "area", "VORONOI") in settings
    addon.unregister()
    try:
        for name in PARENT_MENUS:
            assert draw_menu_entry not in getattr(bpy.types, name)._dyn_ui_initialize()
        assert not hasattr(bpy.types, "VIEW3D_MT_lapis")
    finally:
        addon.register()


def test_the_shape_index_legend_names_the_shapes(scene):
    add_mesh("Torus", *torus(24, 12))
    names = ("label", "-1 cup, -0.5 rut, 0 saddle, 0.5 ridge, 1 cap")
    for call, shown in ((lambda: bpy.ops.mesh.lapis_principal_curvatures(), True),
                        (lambda: bpy.ops.mesh.lapis_principal_curvatures(display="curvedness"), False),
                        (lambda: bpy.ops.mesh.lapis_curvature(kind="MEAN"), False)):
        assert call() == {"FINISHED"}
        log = []
        bpy.types.VIEW3D_PT_lapis_curvature.draw(type("FakePanel", (), {"layout": _Recorder(log)})(), bpy.context)
        assert (names in log) == shown, bpy.context.scene.lapis.legend_attribute


def test_each_button_has_its_own_tooltip_naming_what_it_computes(scene):
    """Blender asks an operator's ``description`` for the tooltip of a button with its properties:
    three Curvature buttons shared one tooltip, as did the four Smooth buttons."""
    from types import SimpleNamespace

    def tooltip(idname, **properties):
        operator_type = getattr(bpy.types, idname)  # the registered class
        return operator_type.description(bpy.context, SimpleNamespace(**properties))

    curvature = {kind: tooltip("MESH_OT_lapis_curvature", kind=kind) for kind in ("UNIFORM_MEAN", "MEAN", "GAUSSIAN")}
    # The button says "Uniform Laplacian", the report "uniform mean curvature": the tooltip names both.
    assert curvature["UNIFORM_MEAN"].startswith("Uniform mean curvature H_U = |L_U| / 2, from the uniform Laplacian")
    assert curvature["UNIFORM_MEAN"].endswith("Stored per vertex as 'mean_curvature_uniform', shown as the colors "
                                              "'mean_curvature_uniform_color'")
    assert "'mean_curvature_color'" in curvature["MEAN"] and "H = 1/r" in curvature["MEAN"]
    assert "Signed" not in curvature["MEAN"]
    assert "with Signed, positive where convex" in tooltip("MESH_OT_lapis_curvature", kind="MEAN", signed=True)
    assert "'gaussian_curvature'" in curvature["GAUSSIAN"] and "angle sum" in curvature["GAUSSIAN"]
    smooth = {method: tooltip("MESH_OT_lapis_smooth", method=method) for method in ("UNIFORM", "COTAN", "TAUBIN", "IMPLICIT")}
    assert smooth["UNIFORM"].startswith("Uniform Laplacian smoothing, x' = x + Step (neighbors' average - x)")
    assert "cotan-weighted" in smooth["COTAN"] and "Pass Band" in smooth["TAUBIN"] and "backward Euler" in smooth["IMPLICIT"]
    enhance = {method: tooltip("MESH_OT_lapis_enhance", method=method) for method in ("UNIFORM", "COTAN")}
    assert enhance["COTAN"].startswith("Exaggerate detail: x* = x_out + alpha (x_in - x_out)")
    assert "Laplace-Beltrami smoothing" in enhance["COTAN"] and "uniform smoothing" in enhance["UNIFORM"]
    for tips in (curvature, smooth, enhance):
        assert len(set(tips.values())) == len(tips)
        assert all("Edit Mode: the selected vertices" in tip for tip in tips.values()) == (tips is not curvature)
    assert tooltip("MESH_OT_lapis_curvature", kind="") == bpy.types.MESH_OT_lapis_curvature.__doc__
    # No jargon the panel does not explain.
    for items in ("AREA_ITEMS", "METHOD_ITEMS", "SMOOTH_METHOD_ITEMS", "KIND_ITEMS"):
        import addon.properties
        for _, _, description in getattr(addon.properties, items):
            assert "w.r.t." not in description and "the reference" not in description and "k_PB" not in description


class _TextRecorder(_Recorder):
    """A :class:`_Recorder` that also keeps every text the layout would show (labels, the ``text=``
    of buttons and fields)."""

    def __init__(self, log, texts):
        super().__init__(log)
        self.texts = texts

    def _child(self, *args, **kwargs):
        self.texts.append(kwargs.get("heading", ""))
        return _TextRecorder(self.log, self.texts)

    row = column = box = split = _child

    def label(self, text="", **kwargs):
        self.texts.append(text)
        super().label(text=text, **kwargs)

    def prop(self, data, name, **kwargs):
        self.texts.append(kwargs.get("text", ""))
        super().prop(data, name, **kwargs)

    def prop_search(self, data, name, search_data, search_name, **kwargs):
        self.texts.append(kwargs.get("text", ""))
        self.log.append(("prop_search", name, kwargs.get("text")))
        super().prop_search(data, name, search_data, search_name, **kwargs)

    def operator(self, idname, **kwargs):
        self.texts.append(kwargs.get("text", ""))
        return super().operator(idname, **kwargs)


def _lapis_rna_texts():
    """Every name and tooltip Blender shows for Lapis: each operator's label and description, each
    property's name and description, with its enum items' names and descriptions (operators,
    the scene settings, Live Alpha), and the Lapis menu's tooltip (its docstring)."""
    import addon.operators

    def operator_rna(cls):
        module, name = cls.bl_idname.split(".")
        return getattr(getattr(bpy.ops, module), name).get_rna_type()

    structs = [operator_rna(cls) for cls in addon.operators.classes]
    structs += [bpy.context.scene.lapis.bl_rna]
    texts = [bpy.types.VIEW3D_MT_lapis.__dict__.get("bl_description", bpy.types.VIEW3D_MT_lapis.__doc__)]
    texts += [bpy.types.WindowManager.bl_rna.properties["lapis_live_alpha"].description]
    for struct in structs:
        texts += [struct.name, struct.description]
        for prop in struct.properties:
            texts += [prop.name, prop.description]
            if prop.type == "ENUM":
                texts += [text for item in prop.enum_items for text in (item.name, item.description)]
    # The buttons' own tooltips (an operator's description() for its kind or method).
    from types import SimpleNamespace

    for cls, key in ((bpy.types.MESH_OT_lapis_curvature, "kind"), (bpy.types.MESH_OT_lapis_smooth, "method"),
                     (bpy.types.MESH_OT_lapis_enhance, "method")):
        for item in operator_rna(cls).properties[key].enum_items:
            for signed in (False, True):
                texts.append(cls.description(bpy.context, SimpleNamespace(**{key: item.identifier, "signed": signed})))
    return [text for text in texts if text]


def _drawn_texts():
    """The texts the sidebar's panels and the Lapis menu draw, with a legend shown and the active mesh
    having a vertex group."""
    texts = []
    for name in ("VIEW3D_PT_lapis", "VIEW3D_PT_lapis_curvature", "VIEW3D_PT_lapis_smooth", "VIEW3D_PT_lapis_enhance",
                 "VIEW3D_MT_lapis"):
        getattr(bpy.types, name).draw(type("Fake", (), {"layout": _TextRecorder([], texts)})(), bpy.context)
    return [text for text in texts if text]


def _addon_string_literals():
    """The string constants of the add-on's modules other than docstrings: its messages and tooltips
    (the core's errors reach users inside reports)."""
    import ast

    import addon

    literals = []
    for path in sorted(pathlib.Path(addon.__file__).parent.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                      if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                      and node.body and isinstance(node.body[0], ast.Expr)
                      and isinstance(node.body[0].value, ast.Constant)}
        literals += [(f"{path.name}:{node.lineno}", node.value) for node in ast.walk(tree)
                     if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings]
    return literals


def test_the_export_operator_has_one_name_in_the_sidebar_the_menu_and_f3(scene):
    """The legend's button said "Export Values…", the menu "Export Curvature Values…" and F3 (the
    operator's label) "Export Lapis Values"."""
    add_mesh("Sphere", *icosphere(2))
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # (the legend, with its button, is drawn)
    label = bpy.ops.mesh.lapis_export_values.get_rna_type().name
    assert label == "Export Curvature Values"
    for name in ("VIEW3D_PT_lapis_curvature", "VIEW3D_MT_lapis"):
        texts = []
        getattr(bpy.types, name).draw(type("Fake", (), {"layout": _TextRecorder([], texts)})(), bpy.context)
        assert [text for text in texts if "Export" in text] == [label + "…"], name


def test_the_legend_is_titled_with_a_readable_name_of_what_it_shows(scene):
    """The legend's title was the attribute's identifier ("principal_curvature_max (coolwarm)"):
    it names the quantity as the principal operator's Show menu does, and the curvature kinds as
    the reports do."""
    from addon.operators.curvature import KIND_LABEL

    add_mesh("Sphere", *icosphere(2))
    display = {item.identifier: item.name
               for item in bpy.ops.mesh.lapis_principal_curvatures.get_rna_type().properties["display"].enum_items}
    assert set(display) == {"principal_curvature_max", "principal_curvature_min", "shape_index", "curvedness"}

    def title():
        texts = []
        bpy.types.VIEW3D_PT_lapis_curvature.draw(type("Fake", (), {"layout": _TextRecorder([], texts)})(),
                                                 bpy.context)
        colormap = bpy.context.scene.lapis.legend_colormap
        return next(text for text in texts if text.endswith(f" ({colormap})"))

    for identifier, name in display.items():
        assert bpy.ops.mesh.lapis_principal_curvatures(display=identifier) == {"FINISHED"}
        assert bpy.context.scene.lapis.legend_attribute == identifier
        assert title() == f"{name} ({bpy.context.scene.lapis.legend_colormap})"
    assert "Maximum Principal" in display.values() and "Shape Index" in display.values()
    for kind, label in KIND_LABEL.items():
        assert bpy.ops.mesh.lapis_curvature(kind=kind) == {"FINISHED"}
        assert title() == f"{label} ({bpy.context.scene.lapis.legend_colormap})"


def test_the_vertex_group_row_has_one_name_in_the_sidebar_and_the_redo_panels(scene, capfd, monkeypatch):
    """The sidebar called it "Mask", the redo panels "Vertex Group" (as Blender's modifiers do)."""
    from types import SimpleNamespace

    obj = add_mesh("Sphere", *icosphere(2))
    obj.vertex_groups.new(name="group")
    rows = []
    for name in ("VIEW3D_PT_lapis_smooth", "VIEW3D_PT_lapis_enhance"):
        getattr(bpy.types, name).draw(type("Fake", (), {"layout": _TextRecorder(rows, [])})(), bpy.context)
    for idname in ("lapis_smooth", "lapis_enhance", "lapis_enhance_repair"):
        rna = getattr(bpy.ops.mesh, idname).get_rna_type()
        operator = SimpleNamespace(bl_rna=rna, **{p.identifier: getattr(p, "default", None) for p in rna.properties})
        getattr(bpy.types, f"MESH_OT_{idname}").draw(SimpleNamespace(layout=_TextRecorder(rows, []), **vars(operator)),
                                                     bpy.context)
    searches = [entry for entry in rows if entry[0] == "prop_search"]
    assert len(searches) == 5
    assert all(entry[1] == "vertex_group" and entry[2] == "Vertex Group" for entry in searches), searches
    # The refusal of a group the mesh lacks names the field as the panels do.
    # (headless, the property: a script sets it)
    with pytest.raises(RuntimeError):
        bpy.ops.mesh.lapis_smooth(vertex_group="Gone")
    out = capfd.readouterr().out + capfd.readouterr().err
    assert "'Sphere' has no vertex group 'Gone': set vertex_group to one of its vertex groups, or to ''" in out
    from addon.operators import common

    monkeypatch.setattr(common, "with_interface", lambda: True)
    with pytest.raises(RuntimeError):
        bpy.ops.mesh.lapis_smooth(vertex_group="Gone")
    out = capfd.readouterr().out + capfd.readouterr().err
    assert "'Sphere' has no vertex group 'Gone': choose one of its vertex groups, or leave Vertex Group empty" in out
    assert "mask" not in out.lower()


def test_no_text_a_user_sees_points_to_the_exercise_or_its_figures(scene):
    """An artist does not know which exercise Lapis reproduces: no label, tooltip or message says
    "the exercise" or "(Figure 7)"; each describes the behavior itself."""
    obj = add_mesh("Sphere", *icosphere(2))
    obj.vertex_groups.new(name="group")
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # (the legend is drawn too)
    shown = _lapis_rna_texts() + _drawn_texts()
    assert "Enhance, Repair Folds, Repeat" in shown
    for text in shown:
        assert "exercise" not in text.lower() and "figure" not in text.lower(), text
        assert "mask" not in text.lower(), text  # (the panels and Blender's modifiers say Vertex Group)
    for where, text in _addon_string_literals():
        assert "exercise" not in text.lower() and "figure " not in text.lower(), (where, text)


#: British spellings no text a user sees may use: Blender's interface is in American English
#: ("Color Attribute", "Neighbors", "Gray"), and so is Lapis'. Whole words (``\b``), so identifiers
#: left as they were (``_edge_neighbours``, ``colour_range``) do not match; all-capital words are
#: Blender's enum identifiers (``{'CANCELLED'}``).
BRITISH = re.compile(r"\b(?:(?:re|un)?colour(?:s|ed|ing|ful|less)?|gre(?:y|ys|yed|ying|yish)"
                     r"|neighbour(?:s|ing|hoods?)?|behaviour(?:s|al)?|(?:un)?normalis(?:e|ed|es|ing|ation)"
                     r"|centre[sd]?|centring|favour(?:s|ed|ing|able|ite)?|analys(?:e|ed|es|ing)"
                     r"|recognis(?:e|ed|es|ing)|minimis(?:e|ed|es|ing|ation)|optimis(?:e|ed|es|ing|ation)"
                     r"|visualis(?:e|ed|es|ing|ation)|regularis(?:e|ed|es|ing)|labell(?:ed|ing)|cancell(?:ed|ing)"
                     r"|licence|(?:un)?honour(?:s|ed|ing)?)\b", re.IGNORECASE)


def _british(text):
    return [word for word in BRITISH.findall(text) if not word.isupper()]


class _FakeOperator:
    """An operator's settings as plain attributes, with the class's methods (``draw_range``) bound to it."""

    def __init__(self, cls, **values):
        self.__dict__.update(values, _cls=cls)

    def __getattr__(self, name):
        import types

        value = getattr(self._cls, name)
        return types.MethodType(value, self) if isinstance(value, types.FunctionType) else value


def _redo_panel_texts():
    """The texts each Lapis operator's redo panel draws, for every value of its kind or method."""
    import addon.operators

    texts = []
    for cls in addon.operators.classes:
        if "draw" not in vars(cls):
            continue
        module, name = cls.bl_idname.split(".")
        rna = getattr(getattr(bpy.ops, module), name).get_rna_type()
        defaults = {p.identifier: getattr(p, "default", None) for p in rna.properties}
        key = next((k for k in ("kind", "method") if k in rna.properties), None)
        for value in [item.identifier for item in rna.properties[key].enum_items] if key else [None]:
            values = dict(defaults, **({key: value} if key else {}))
            cls.draw(_FakeOperator(cls, bl_rna=rna, layout=_TextRecorder([], texts), **values), bpy.context)
    return [text for text in texts if text]


def _script_string_literals():
    """The string constants of the batch script (its --help, progress, warnings and errors), its
    Blender-side half and the figure script (whose text is docs/beyond.md's)."""
    import ast

    scripts = pathlib.Path(__file__).resolve().parent.parent / "scripts"
    paths = [scripts / "lapis_batch.py", scripts / "_lapis.py", scripts / "render_figures.py",
             *sorted((scripts / "lapisbatch").glob("*.py"))]
    return [(f"{path.name}:{node.lineno}", node.value) for path in paths
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
            if isinstance(node, ast.Constant) and isinstance(node.value, str)]


def test_no_text_a_user_sees_is_in_british_spelling(scene):
    """Lapis said colour, grey, neighbour, normalised, centred where Blender's own interface says
    color, gray, neighbor: every name, tooltip, drawn label and message is American now."""
    obj = add_mesh("Sphere", *icosphere(2))
    obj.vertex_groups.new(name="group")
    bpy.ops.mesh.lapis_curvature(kind="MEAN")  # (the legend is drawn too)
    shown = _lapis_rna_texts() + _drawn_texts() + _redo_panel_texts()
    assert "Color Range" in shown and "Live Curvature Colors" in shown and "Solver Steps" in shown
    for text in shown:
        assert not _british(text), text
    # The add-on's and the scripts' literals: messages, tooltips, --help. Two are identifiers kept
    # as they were (an operator attribute read with getattr, a scratch buffer's key).
    kept = {"recoloured", "neighbour"}
    for where, text in _addon_string_literals() + _script_string_literals():
        assert text in kept or not _british(text), (where, text)
    assert _british("Colour, grey; neighbours' centre") == ["Colour", "grey", "neighbours", "centre"]
    assert not _british("colour_range _edge_neighbours {'CANCELLED'} color gray neighbor center")


@pytest.mark.parametrize("mode", ["SCULPT", "WEIGHT_PAINT"])
def test_in_sculpt_or_weight_paint_mode_the_tab_says_why_its_buttons_are_gone(scene, mode):
    add_mesh("Sphere", *icosphere(2))
    bpy.ops.object.mode_set(mode=mode)
    try:
        assert bpy.types.VIEW3D_PT_lapis.poll(bpy.context)
        for name in ("VIEW3D_PT_lapis_curvature", "VIEW3D_PT_lapis_smooth", "VIEW3D_PT_lapis_enhance"):
            assert not getattr(bpy.types, name).poll(bpy.context)
        log = []
        bpy.types.VIEW3D_PT_lapis.draw(type("FakePanel", (), {"layout": _Recorder(log)})(), bpy.context)
        assert log == [("label", "Switch to Object Mode or mesh Edit Mode")]
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def test_the_principal_button_says_it_uses_the_voronoi_area_when_the_sidebar_says_barycentric(scene):
    add_mesh("Sphere", *icosphere(2))
    note = ("label", "Principal / Shape Index: mixed Voronoi")
    for area, shown in (("BARYCENTRIC", True), ("VORONOI", False)):
        bpy.context.scene.lapis.area = area
        log = []
        bpy.types.VIEW3D_PT_lapis_curvature.draw(type("FakePanel", (), {"layout": _Recorder(log)})(), bpy.context)
        assert (note in log) == shown
        assert ("set", "mesh.lapis_principal_curvatures", "area", "VORONOI") in log


def test_enhance_and_repair_says_when_no_round_was_kept(scene, capfd):
    # With 30 repair iterations round 1 of this α = 6 stays flipped and is undone: the message said
    # "Enhanced and repaired … Try … more repair iterations" and "after 50 uniform iterations"
    # where the panel said 30.
    obj = import_mesh("bunny.obj")
    before = positions(obj)
    assert bpy.ops.mesh.lapis_enhance_repair(method="COTAN", iterations=30, alpha=6.0, rounds=2,
                                             repair_iterations=30) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "Warning: Nothing changed: 34,835 vertices of 'bunny' not enhanced (2 rounds, alpha 6); stopped early: " \
           "'bunny' round 1: " in out
    assert "after 50 uniform iterations (30, then 20 of Extra Repair), so that round was undone: no round kept, " \
           "the mesh is unchanged. Try a smaller alpha\n" in out
    np.testing.assert_array_equal(positions(obj), before)
    bpy.ops.mesh.lapis_enhance_repair(method="COTAN", iterations=10, alpha=2.0, rounds=1)
    assert "(1 round, alpha 2)" in capfd.readouterr().out
    # A mesh nothing of which can move says so, as Smooth and Enhance do (it said "Enhanced and repaired").
    tri = add_mesh("Tri", np.eye(3), [[0, 1, 2]])
    for other in bpy.context.selected_objects:
        other.select_set(other == tri)
    bpy.context.view_layer.objects.active = tri
    assert bpy.ops.mesh.lapis_enhance_repair() == {"FINISHED"}
    assert "; nothing moved: every vertex is on a boundary" in capfd.readouterr().out


def test_implicit_smoothing_warns_when_a_part_shrinks_to_almost_nothing(scene, capfd, monkeypatch):
    from addon.operators import common

    V, F = icosphere(2)
    obj = add_mesh("Small", V, F)
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=3, time_step=3.0) == {"FINISHED"}  # (to ~4 %)
    out = capfd.readouterr().out
    assert out.startswith("Warning: Smoothed 162 vertices of 'Small'")
    assert "; 1 part shrank to " in out and "% of its size or less (big implicit steps draw small closed parts " \
        "together fast): use a smaller time_step or fewer iterations, or preserve_volume=True" in out  # (headless)
    monkeypatch.setattr(common, "with_interface", lambda: True)
    obj.data.vertices.foreach_set("co", np.asarray(V, dtype=np.float32).reshape(-1))
    obj.data.update()
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=3, time_step=3.0) == {"FINISHED"}
    assert "together fast): undo (Ctrl+Z) and use a smaller Time Step or fewer Solver Steps, or Preserve Volume" \
        in capfd.readouterr().out
    monkeypatch.undo()
    # Below 1 % a part is all but gone: said so, not as "8.3e-26 %".
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=5, time_step=10.0) == {"FINISHED"}
    assert "; 1 part shrank to almost nothing, below 1 % of its size, (big implicit steps" in capfd.readouterr().out
    bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=1, time_step=1.0)
    assert "shrank" not in capfd.readouterr().out


# -- a call that moves nothing says why --------------------------------------------------------------------


def _summary(out):
    return [line for line in out.splitlines() if line.startswith(("Info: ", "Warning: "))][-1]


@pytest.mark.parametrize("op, props", [
    ("lapis_smooth", dict(method="UNIFORM")), ("lapis_smooth", dict(method="COTAN")),
    ("lapis_smooth", dict(method="TAUBIN")), ("lapis_smooth", dict(method="IMPLICIT")),
    ("lapis_enhance", dict(method="COTAN")), ("lapis_enhance_repair", dict(method="UNIFORM"))])
def test_a_call_that_moves_nothing_names_the_cause(scene, capfd, monkeypatch, op, props):
    """"Nothing moved with these settings" named no setting, and a vertex group that pins every
    vertex was said to be a boundary, "or not selected, or of weight 0": each cause is named."""
    from addon.operators import common

    call = getattr(bpy.ops.mesh, op)

    def unmoved(obj, expected, **more):
        before = positions(obj)
        capfd.readouterr()
        assert call(**props, **more) == {"FINISHED"}
        summary = _summary(capfd.readouterr().out)
        np.testing.assert_array_equal(positions(obj), before)
        assert summary.endswith(expected) or expected + "; " in summary, summary
        assert summary.count("nothing moved") == 1, summary

    V, F = icosphere(2)
    obj = add_mesh("Sphere", V * (1 + 0.05 * np.sin(7 * V[:, :1])), F)
    # A vertex group without vertices, or all of weight 1 and inverted.
    group = obj.vertex_groups.new(name="Pin")
    unmoved(obj, "; nothing moved: vertex group 'Pin' gives every vertex weight 0 (it is empty, or its weights are "
                 "0)", vertex_group="Pin")
    group.add(range(len(V)), 1.0, "REPLACE")
    unmoved(obj, "; nothing moved: the inverted vertex group 'Pin' gives every vertex weight 0 (its weights are "
                 "all 1)", vertex_group="Pin", invert_vertex_group=True)
    # The settings: no iterations, a step of 0, alpha 1.
    if op == "lapis_smooth":
        count = "solver steps" if props["method"] == "IMPLICIT" else "iterations"
        unmoved(obj, f"; nothing moved: 0 {count}", iterations=0)
        if props["method"] in ("UNIFORM", "COTAN"):  # (implicit's Time Step is at least 1e-6; Taubin refuses 0)
            unmoved(obj, "; nothing moved: step=0", step=0.0)
            monkeypatch.setattr(common, "with_interface", lambda: True)
            unmoved(obj, "; nothing moved: a Step of 0", step=0.0)
            monkeypatch.undo()
    elif op == "lapis_enhance":
        unmoved(obj, "; nothing moved: 0 iterations", iterations=0)
        unmoved(obj, "; nothing moved: step=0", step=0.0)
        unmoved(obj, "; nothing moved: alpha=1, which gives the mesh back as it was", alpha=1.0)
    else:  # (its repair's uniform iterations move the mesh unless there are none, or the step is 0)
        unmoved(obj, "; nothing moved: step=0", step=0.0)
        unmoved(obj, "; nothing moved: alpha=1, which gives the mesh back as it was, and 0 repair iterations",
                alpha=1.0, repair_iterations=0)
    # A flat strip: every vertex on the boundary.
    strip = add_mesh("Strip", [(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)], [(0, 1, 2), (1, 3, 2)])
    obj.select_set(False)
    unmoved(strip, "; nothing moved: every vertex is on a boundary, a non-manifold edge or a bow-tie, and those "
                   "never move")
    # A grid whose vertex group lets only its boundary move: both causes.
    V, F = grid_plane(9, 9)
    V = np.asarray(V, dtype=float)
    V[:, 2] = 0.1 * np.sin(5 * V[:, 0]) * np.cos(4 * V[:, 1])  # (not flat: it would move)
    grid = add_mesh("Grid", V, F)
    strip.select_set(False)
    rim = np.flatnonzero((V[:, 0] == 0) | (V[:, 0] == 1) | (V[:, 1] == 0) | (V[:, 1] == 1))
    grid.vertex_groups.new(name="Rim").add(rim.tolist(), 1.0, "REPLACE")
    unmoved(grid, "; nothing moved: every vertex is on a boundary, a non-manifold edge or a bow-tie, or of weight 0 "
                  "in vertex group 'Rim', and those never move", vertex_group="Rim")


@pytest.mark.parametrize("op, props, expected", [
    # Laplace-Beltrami on a regular grid: its cotan weights balance exactly, in float64 too.
    ("lapis_smooth", dict(method="COTAN"), "; nothing moved: the Laplacian is zero at every vertex that may move"),
    ("lapis_enhance", dict(method="COTAN"), "; nothing moved: the Laplacian is zero at every vertex that may move"),
    # Uniform: its neighbours' mean is the vertex up to float64's rounding, far below float32's. It
    # was reported as moved ("Smoothed ...", nothing more), the float64 results differing.
    ("lapis_smooth", dict(method="UNIFORM"), "; nothing moved: every change was below the float32 rounding"),
    ("lapis_enhance", dict(method="UNIFORM"), "; nothing moved: every change was below the float32 rounding"),
    ("lapis_smooth", dict(method="TAUBIN"), "; nothing moved: every change was below the float32 rounding"),
])
def test_smoothing_a_flat_regular_grid_moves_nothing_and_says_why(scene, capfd, op, props, expected):
    obj = add_mesh("Grid", *grid_plane(13, 13))
    before = positions(obj)
    capfd.readouterr()
    assert getattr(bpy.ops.mesh, op)(**props, iterations=3) == {"FINISHED"}
    np.testing.assert_array_equal(positions(obj), before)
    assert expected in _summary(capfd.readouterr().out)


def test_an_implicit_result_beyond_blenders_coordinates_is_refused(scene, capfd, monkeypatch):
    """The smooth operator's overflow refusal for implicit smoothing. No time step overflows (a
    step that spreads the mesh out is refused by the core as unstable), but Preserve Volume's
    rescaling can, near float32's largest numbers: a flat ellipsoid drawn rounder grows back
    thicker, past the half of float32's maximum that Lapis writes. The mesh is left unchanged."""
    from addon.operators import common

    limit = float(np.finfo(np.float32).max) / 2
    V, F = icosphere(2)
    s = 1e37
    V = V * [s, s, 0.2 * s]
    V[:, 2] += limit - 0.2 * s * 1.02  # (its top 2 % of its height below the limit)
    obj = add_mesh("Flat", V, F)
    before = positions(obj)
    assert np.abs(before).max() < limit
    with pytest.raises(RuntimeError, match=re.escape(
            "'Flat': the result would overflow Blender's coordinates; move or scale the mesh nearer the origin, or "
            "call with preserve_volume=False (mesh left unchanged)")):
        bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=3, time_step=1.0, preserve_volume=True)
    np.testing.assert_array_equal(positions(obj), before)
    monkeypatch.setattr(common, "with_interface", lambda: True)
    with pytest.raises(RuntimeError, match=re.escape("nearer the origin, or untick Preserve Volume (mesh left")):
        bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=3, time_step=1.0, preserve_volume=True)
    np.testing.assert_array_equal(positions(obj), before)
    # Without Preserve Volume it shrinks, and fits.
    assert bpy.ops.mesh.lapis_smooth(method="IMPLICIT", iterations=3, time_step=1.0) == {"FINISHED"}
    assert np.abs(positions(obj)).max() < limit
    # A mesh already beyond the limit: no setting helps, and the refusal says so.
    obj.data.vertices.foreach_set("co", (before + [0, 0, 0.05 * limit]).astype(np.float32).reshape(-1))
    obj.data.update()
    with pytest.raises(RuntimeError, match=re.escape("overflow Blender's coordinates; its coordinates reach beyond "
                                                     "1.7e+38 already: move or scale it nearer the origin")):
        bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=1)

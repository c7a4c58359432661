"""Issue 4 through the operators: every kind of bad or unusual input, one test (or a few) per case.

Rules checked throughout: no traceback reaches the user (operators return FINISHED or CANCELLED with a
report), nothing NaN/inf is written, a refusal leaves the mesh bit-exactly as it was. Reports are printed
by the bpy module ("Warning: ...", "Info: ..."), so they are read from the captured output.
docs/robustness.md lists what each case does.
"""

import re

import numpy as np
import pytest

from blender_fixtures import add_mesh, attribute, bpy, positions, run, scene, set_polygons  # noqa: F401
from addon.core.primitives import icosphere

OPERATORS = [
    ("lapis_curvature", dict(kind="UNIFORM_MEAN")),
    ("lapis_curvature", dict(kind="MEAN", area="VORONOI")),
    ("lapis_curvature", dict(kind="MEAN", signed=True)),
    ("lapis_curvature", dict(kind="GAUSSIAN")),
    ("lapis_smooth", dict(method="UNIFORM")),
    ("lapis_smooth", dict(method="COTAN")),
    ("lapis_smooth", dict(method="COTAN", clamp_weights=True)),
    ("lapis_enhance", dict(method="UNIFORM")),
    ("lapis_enhance", dict(method="COTAN")),
    ("lapis_enhance", dict(method="COTAN", clamp_weights=True)),
]
ATTRIBUTE = {"UNIFORM_MEAN": "mean_curvature_uniform", "MEAN": "mean_curvature", "GAUSSIAN": "gaussian_curvature"}


def _bumpy(subdivisions=2, seed=0, scale=1.0):
    V, F = icosphere(subdivisions)
    V = V * (1 + 0.05 * np.random.default_rng(seed).standard_normal((len(V), 1)))
    return V * scale, F


def _run_all_finite(obj, op, props):
    """Run ``op`` on ``obj``; assert it finished and wrote only finite numbers. Returns (before, after)."""
    before = positions(obj)
    assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}
    after = positions(obj)
    assert np.isfinite(after).all()
    for name in obj.data.attributes.keys():
        attr = obj.data.attributes[name]
        if attr.data_type in {"FLOAT", "FLOAT_COLOR"} and attr.domain == "POINT":
            assert np.isfinite(attribute(obj, name)).all(), name
    return before, after


def _values(obj, props):
    return attribute(obj, ATTRIBUTE[props["kind"]]).astype(np.float64)


# -- empty, single triangle, loose geometry ---------------------------------------------------------------


@pytest.mark.parametrize("op, props", OPERATORS)
def test_empty_and_loose_only_are_refused_untouched(scene, op, props):
    add_mesh("Empty", np.zeros((0, 3)), [])
    with pytest.raises(RuntimeError, match="no vertices"):
        getattr(bpy.ops.mesh, op)(**props)
    scene.objects["Empty"].select_set(False)
    mesh = bpy.data.meshes.new("Edges")
    mesh.from_pydata([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], [[0, 1], [1, 2]], [])
    obj = bpy.data.objects.new("Edges", mesh)
    scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    before = positions(obj)
    names = set(obj.data.attributes.keys())
    with pytest.raises(RuntimeError, match="no faces"):
        getattr(bpy.ops.mesh, op)(**props)
    np.testing.assert_array_equal(positions(obj), before)
    assert set(obj.data.attributes.keys()) == names


def test_single_triangle_nothing_moves_and_says_so(scene, capfd):
    obj = add_mesh("Tri", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    for op, props in OPERATORS:
        before, after = _run_all_finite(obj, op, props)
        np.testing.assert_array_equal(after, before)
    out = capfd.readouterr().out
    assert "nothing moved: every vertex is on a boundary" in out
    assert "3 vertices without a value (gray)" in out


# -- zero-area, collinear, duplicate vertices, slivers --------------------------------------------------


@pytest.mark.parametrize("op, props", OPERATORS)
def test_zero_area_and_collinear_triangles(scene, op, props):
    V, F = _bumpy()
    a, b, c = F[0]
    V[c] = 0.5 * (V[a] + V[b])  # collinear triangle
    a, b, c = F[30]
    V[b] = V[a] + 1e-9 * (V[c] - V[a])  # nearly zero-length edge
    _run_all_finite(add_mesh("Flat", V, F), op, props)


def test_collinear_triangle_leaves_its_vertices_without_mean_curvature(scene, capfd):
    V, F = _bumpy()
    a, b, c = F[0]
    V[c] = 0.5 * (V[a] + V[b])  # c on the segment a-b: zero area, no coincident corners
    obj = add_mesh("Collinear", V, F)
    _run_all_finite(obj, "lapis_curvature", dict(kind="MEAN"))
    H = _values(obj, dict(kind="MEAN"))
    assert (H[[a, b, c]] == 0.0).all() and np.count_nonzero(H) == len(V) - 3
    out = capfd.readouterr().out
    assert "'Collinear' has 1 triangle of zero area (collinear corners" in out and "coincident" not in out
    _run_all_finite(obj, "lapis_curvature", dict(kind="GAUSSIAN"))  # its angle sum is right
    assert np.count_nonzero(_values(obj, dict(kind="GAUSSIAN"))) == len(V)
    assert "zero area" not in capfd.readouterr().out
    assert bpy.ops.mesh.lapis_principal_curvatures() == {"FINISHED"}
    assert "1 triangle of zero area" in capfd.readouterr().out
    assert (attribute(obj, "principal_curvature_max")[[a, b, c]] == 0.0).all()


def test_a_t_junction_anywhere_gets_no_false_mean_curvature(scene, capfd):
    # The flat T-junction sheet turned and moved: in float32 its middle vertex is off the line by
    # the rounding, and got H = 4.6 with no warning (0 is right).
    from test_curvature import t_junction

    V, P, v = t_junction()
    Q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    obj = add_mesh("Knife", 0.37 * V @ Q.T + [1.7, -2.2, 3.1], P)
    _run_all_finite(obj, "lapis_curvature", dict(kind="MEAN"))
    assert _values(obj, dict(kind="MEAN"))[v] == 0.0
    out = capfd.readouterr().out
    assert "'Knife' has 1 triangle of zero area (collinear corners, to the rounding" in out
    # A far loose vertex: the one vertex without a value, and no triangle made "thin" by it.
    obj.select_set(False)
    V, F = _bumpy()
    add_mesh("Loose", np.vstack((V, [[1e4, 0.0, 0.0]])), F)
    _run_all_finite(bpy.context.active_object, "lapis_curvature", dict(kind="MEAN"))
    out = capfd.readouterr().out
    assert "; 1 vertex without a value (gray)" in out and "zero area" not in out


def test_duplicate_vertices_get_no_curvature_and_a_warning(scene, capfd):
    V, F = _bumpy()
    n = len(V)
    V = np.vstack([V, V[0]])  # vertex n sits exactly on vertex 0
    i = int(np.flatnonzero((F == 0).any(axis=1))[0])
    a, b, c = np.roll(F[i], -int(np.flatnonzero(F[i] == 0)[0]))
    F = np.vstack([np.delete(F, i, axis=0), [[0, b, c], [0, n, b]]])  # (0, n, b) has a zero-length edge
    obj = add_mesh("Dup", V, F)
    for kind in ("MEAN", "GAUSSIAN"):
        _run_all_finite(obj, "lapis_curvature", dict(kind=kind))
        values = _values(obj, dict(kind=kind))
        assert values[0] == values[n] == values[b] == 0.0
    assert "1 triangle with coincident vertices" in capfd.readouterr().out
    _run_all_finite(obj, "lapis_smooth", dict(method="COTAN"))


def test_slivers_and_the_clamp_option(scene, capfd):
    V, F = _bumpy(3)
    rng = np.random.default_rng(7)
    V = V + 0.03 * rng.standard_normal(V.shape)  # many obtuse / sliver triangles: negative cotan weights
    from addon.core import MeshTopology
    from addon.core.clamped import negative_weight_edges

    assert negative_weight_edges(V, MeshTopology.from_triangles(len(V), F)) > 0
    a = add_mesh("Exact", V, F)
    _, exact = _run_all_finite(a, "lapis_enhance", dict(method="COTAN"))
    a.select_set(False)
    b = add_mesh("Clamped", V, F)
    _, clamp = _run_all_finite(b, "lapis_enhance", dict(method="COTAN", clamp_weights=True))
    assert not np.array_equal(exact, clamp)
    assert "weights clamped" in capfd.readouterr().out


# -- non-manifold edges, bow-ties, orientation ----------------------------------------------------------


def _with_fin(V, F):
    """Add a triangle on an existing edge: that edge gets three faces."""
    a, b = F[0][:2]
    V = np.vstack([V, 0.5 * (V[a] + V[b]) * 1.5])
    return V, np.vstack([F, [[a, b, len(V) - 1]]]), (a, b)


@pytest.mark.parametrize("op, props", OPERATORS)
def test_non_manifold_edges_are_fixed(scene, op, props, capfd):
    V, F, (a, b) = _with_fin(*_bumpy())
    obj = add_mesh("Fin", V, F)
    before, after = _run_all_finite(obj, op, props)
    np.testing.assert_array_equal(after[[a, b]], before[[a, b]])
    if op == "lapis_curvature":
        assert (_values(obj, props)[[a, b]] == 0).all()
    out = capfd.readouterr().out
    assert "1 non-manifold edge" in out
    _assert_defect_says_what_it_means_here(out, op)


def _assert_defect_says_what_it_means_here(out, op):
    """A curvature call's defect warning speaks of curvature, a smoothing's or enhancement's of
    moving (both said "not moved and get no curvature")."""
    warning = next(line for line in out.splitlines() if "non-manifold edge" in line or "bow-tie vert" in line)
    if op in ("lapis_curvature", "lapis_principal_curvatures"):
        assert (": the vertices there get no curvature and show gray (to select them: in Edit Mode, "
                "bpy.ops.mesh.select_non_manifold(") in warning
        assert "moved" not in warning
    else:
        assert (": the vertices there are not moved (to select them: in Edit Mode, "
                "bpy.ops.mesh.select_non_manifold(") in warning
        assert "curvature" not in warning and "gray" not in warning


@pytest.mark.parametrize("op, props", OPERATORS + [
    ("lapis_principal_curvatures", dict()), ("lapis_enhance_repair", dict(rounds=1)),
    ("lapis_smooth", dict(method="TAUBIN")), ("lapis_smooth", dict(method="IMPLICIT", iterations=1))])
def test_the_closing_report_says_warnings_came_before_it(scene, op, props, capfd, monkeypatch):
    # Blender's status bar shows a call's last report only: an Info summary after a defect
    # warning hid the warning there. The summary is then a warning itself and counts them (with a
    # window: headless, as here and in the batch script, every report is printed anyway).
    from addon.operators import common

    V, F, _ = _with_fin(*_bumpy())
    obj = add_mesh("Fin", V, F)
    _run_all_finite(obj, op, props)
    last = [line for line in capfd.readouterr().out.splitlines() if line.startswith(("Info:", "Warning:"))][-1]
    assert "before this" not in last
    monkeypatch.setattr(common, "with_interface", lambda: True)
    obj = add_mesh("Fin", V, F)
    _run_all_finite(obj, op, props)
    lines = [line for line in capfd.readouterr().out.splitlines() if line.startswith(("Info:", "Warning:"))]
    warnings = [line for line in lines[:-1] if "1 non-manifold edge" in line]
    assert warnings and lines[-1].startswith("Warning: ")
    assert lines[-1].endswith(f"({len(lines) - 1} warning{'s' if len(lines) > 2 else ''} before this: see the Info editor)")
    # A clean mesh: the summary stays Info, with no count.
    obj = add_mesh("Clean", *_bumpy())
    for other in bpy.context.selected_objects:
        other.select_set(other == obj)
    bpy.context.view_layer.objects.active = obj
    assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}
    last = [line for line in capfd.readouterr().out.splitlines() if line.startswith(("Info:", "Warning:"))][-1]
    assert "before this" not in last


def _bowtie(scale=1.0):
    V, F = _bumpy()
    V2, F2 = V + [0, 0, -2.0], F + len(V)
    top, bottom = int(np.argmax(V2[:, 2])), int(np.argmin(V[:, 2]))
    F2[F2 == top + len(V)] = bottom
    V2[top] = V[bottom] + [0, 0, -3]  # the unused vertex, far away
    return np.vstack([V, V2]) * scale, np.vstack([F, F2]), bottom, top + len(V)


@pytest.mark.parametrize("op, props", OPERATORS)
def test_bowtie_vertex_is_fixed_and_undefined(scene, op, props, capfd):
    V, F, shared, unused = _bowtie()
    obj = add_mesh("Bowtie", V, F)
    before, after = _run_all_finite(obj, op, props)
    np.testing.assert_array_equal(after[[shared, unused]], before[[shared, unused]])
    if op == "lapis_curvature":
        values = _values(obj, props)
        assert values[shared] == 0 and values[unused] == 0
    else:
        assert not np.array_equal(after, before)
    out = capfd.readouterr().out
    assert "1 bow-tie vertex" in out
    _assert_defect_says_what_it_means_here(out, op)


def test_inconsistent_orientation_warns_only_where_it_matters(scene, capfd):
    V, F = _bumpy()
    G = F.copy()
    G[5] = G[5][::-1]
    good = add_mesh("Good", V, F)
    _run_all_finite(good, "lapis_curvature", dict(kind="MEAN", signed=False))
    reference = _values(good, dict(kind="MEAN"))
    good.select_set(False)
    obj = add_mesh("Flipped", V, G)
    _run_all_finite(obj, "lapis_curvature", dict(kind="MEAN", signed=False))
    np.testing.assert_array_equal(_values(obj, dict(kind="MEAN")), reference)  # unsigned: winding-free
    assert "opposite orientation" not in capfd.readouterr().out
    _run_all_finite(obj, "lapis_curvature", dict(kind="MEAN", signed=True))
    assert "3 edges between faces of opposite orientation" in capfd.readouterr().out


def test_closed_mesh_wound_inward_warns_and_its_signed_curvature_is_taken_towards_the_outside(scene, capfd):
    # SPEC 1.2: signed H is positive where the surface is convex w.r.t. its outward normal (a sphere
    # has H = +1/r), whichever way the faces happen to be wound.
    V, F = _bumpy()
    outward = add_mesh("Outward", V, F)
    _run_all_finite(outward, "lapis_curvature", dict(kind="MEAN", signed=True))
    right = _values(outward, dict(kind="MEAN"))
    assert np.mean(right > 0) > 0.75  # (some bumps are dents)
    assert "wound inward" not in capfd.readouterr().out
    assert bpy.ops.mesh.lapis_principal_curvatures() == {"FINISHED"}
    principal = {name: attribute(outward, name) for name in ("principal_curvature_max", "principal_curvature_min",
                                                             "shape_index", "curvedness")}
    outward.select_set(False)
    inward = add_mesh("Inward", V, F[:, ::-1])
    _run_all_finite(inward, "lapis_curvature", dict(kind="MEAN", signed=True))
    np.testing.assert_allclose(_values(inward, dict(kind="MEAN")), right, rtol=1e-6, atol=1e-6 * np.abs(right).max())
    assert "'Inward' has faces wound inward" in capfd.readouterr().out
    assert bpy.ops.mesh.lapis_principal_curvatures() == {"FINISHED"}
    assert "towards its outside" in capfd.readouterr().out
    for name, expected in principal.items():  # max and min swap back: the same as the outward mesh's
        np.testing.assert_allclose(attribute(inward, name), expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max(),
                                   err_msg=name)
    # Live curvature colors recompute the shown values the same way.
    from addon.blender.mesh_io import read_mesh
    from addon.operators.curvature import recompute_shown_curvature

    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", signed=True) == {"FINISHED"}
    data = read_mesh(inward)
    recompute_shown_curvature(bpy.context, [data], [data.positions])
    np.testing.assert_allclose(_values(inward, dict(kind="MEAN")), right, rtol=1e-6, atol=1e-6 * np.abs(right).max())
    capfd.readouterr()
    _run_all_finite(inward, "lapis_curvature", dict(kind="MEAN", signed=False))  # unsigned: no matter
    assert "wound inward" not in capfd.readouterr().out
    # Parts wound both ways (a large one inside out, a small one right): neither is flipped, and the
    # warning says so (flipping the whole by its total volume turned the right part's sign).
    inward.select_set(False)
    small = 0.3 * V + [3.0, 0.0, 0.0]
    mixed = add_mesh("Mixed", np.vstack([V, small]), np.vstack([F[:, ::-1], F + len(V)]))
    _run_all_finite(mixed, "lapis_curvature", dict(kind="MEAN", signed=True))
    values = _values(mixed, dict(kind="MEAN"))
    np.testing.assert_allclose(values[:len(V)], -right, rtol=1e-6, atol=1e-6 * np.abs(right).max())
    assert np.mean(values[len(V):] > 0) > 0.75
    out = capfd.readouterr().out
    assert "'Mixed' encloses a negative volume, but its closed parts are wound both ways" in out
    mixed.select_set(False)
    inward.select_set(True)
    assert "wound inward" not in capfd.readouterr().out
    # An open surface has no inside: the winding is the user's choice, no warning.
    inward.select_set(False)
    V, F = _bumpy()
    keep = V[F].mean(axis=1)[:, 2] < 0.5  # the cap above z = 0.5 cut away
    add_mesh("OpenInward", V, F[keep][:, ::-1])
    _run_all_finite(bpy.context.active_object, "lapis_curvature", dict(kind="MEAN", signed=True))
    assert "wound inward" not in capfd.readouterr().out


# -- isolated/unreferenced vertices, holes, disconnected parts ------------------------------------------


@pytest.mark.parametrize("op, props", OPERATORS)
def test_isolated_vertex_holes_and_parts(scene, op, props):
    V, F = _bumpy()
    keep = np.ones(len(F), bool)
    keep[[0, 40, 70]] = False  # three holes
    F = F[keep]
    V2, F2 = _bumpy(seed=1)
    V = np.vstack([V, V2 + [3, 0, 0], [[9, 9, 9]]])  # a second part and an isolated vertex
    F = np.vstack([F, F2 + len(V2)])
    obj = add_mesh("Parts", V, F)
    from addon.core import MeshTopology

    t = MeshTopology.from_triangles(len(V), F)
    fixed = t.fixed_vertices
    assert fixed[-1] and t.boundary_vertices.sum() >= 9
    before, after = _run_all_finite(obj, op, props)
    np.testing.assert_array_equal(after[fixed], before[fixed])
    if op == "lapis_curvature":
        assert (_values(obj, props)[fixed] == 0).all()
    else:
        # the parts do not interact: the second sphere alone gives the same result
        obj.select_set(False)
        alone = add_mesh("Alone", V2 + [3, 0, 0], F2)
        _run_all_finite(alone, op, props)
        np.testing.assert_allclose(positions(alone), after[len(V2):2 * len(V2)], atol=1e-6)


# -- quads, n-gons, concave and non-planar -------------------------------------------------------------


def _polygon_mesh():
    V = [[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0],  # convex quad
         [1, 1, 0.5],  # unused here
         [4, 0, 0], [6, 0, 0], [5.2, 0.4, 0], [4, 2, 0],  # concave quad (reflex at corner 2)
         [8, 0, 0], [11, 0, 0], [11, 3, 0], [10, 3, 0], [9.5, 0.5, 0.6], [9, 3, 0.3], [8, 3, 0]]  # concave non-planar 7-gon
    F = [[0, 1, 2, 3], [5, 6, 7, 8], [9, 10, 11, 12, 13, 14, 15]]
    return np.array(V, float), F


def test_quads_and_ngons_use_blenders_triangles(scene):
    from addon.blender.mesh_io import read_mesh

    V, F = _polygon_mesh()
    obj = add_mesh("Polys", V, F)
    data = read_mesh(obj)
    obj.data.calc_loop_triangles()
    blender = sorted(tuple(sorted(t.vertices)) for t in obj.data.loop_triangles)
    ours = sorted(tuple(sorted(t)) for t in data.topology.triangles.tolist())
    assert ours == blender
    assert (7, 8, 5) not in {tuple(t) for t in data.topology.triangles.tolist()}  # the fan diagonal 5-7 is outside
    for op, props in OPERATORS:
        _run_all_finite(obj, op, props)


def test_quad_mesh_that_becomes_concave_is_retriangulated(scene):
    from addon.blender.mesh_io import read_mesh

    V, F = _polygon_mesh()
    obj = add_mesh("Quad", V[:4], [F[0]])
    first = read_mesh(obj).topology
    obj.data.vertices[2].co = (1, 1.5, 0)
    obj.data.vertices[3].co = (0.2, 0.2, 0)  # now concave at corner 3: the 0-2 diagonal lies outside
    obj.data.update()
    second = read_mesh(obj).topology
    obj.data.calc_loop_triangles()
    assert sorted(map(tuple, second.triangles.tolist())) == sorted(tuple(t.vertices) for t in obj.data.loop_triangles)
    assert not np.array_equal(first.triangles, second.triangles)


def test_loop_triangles_follow_the_positions_lapis_writes(scene):
    """After Lapis moves a mesh, Blender's own split of its quads and n-gons is the new positions'
    (bpy 4.2 kept the old one after a write through the position attribute)."""
    rng = np.random.default_rng(1)
    nx = ny = 9
    V = np.array([[x, y, 0.0] for y in range(ny) for x in range(nx)]) + [0.0, 0.0, 1.0] * rng.normal(0, 0.4, (nx * ny, 3))
    F = [[y * nx + x, y * nx + x + 1, (y + 1) * nx + x + 1, (y + 1) * nx + x] for y in range(ny - 1) for x in range(nx - 1)]
    obj = add_mesh("Bumpy quads", V, F)

    def splits(mesh):
        mesh.calc_loop_triangles()
        return sorted(tuple(sorted(t.vertices)) for t in mesh.loop_triangles)

    before = splits(obj.data)
    assert bpy.ops.mesh.lapis_enhance(method="COTAN", iterations=10, alpha=3.0) == {"FINISHED"}
    fresh = bpy.data.meshes.new("fresh")
    fresh.from_pydata(positions(obj).tolist(), [], F)
    fresh.update()
    assert splits(fresh) != before  # the move changed how Blender splits some quads
    assert splits(obj.data) == splits(fresh)


def _may_flip_reference(P, quads):
    """The quad test with whole-array cross products: per quad, True if it may split along 2-4."""
    p1, p2, p3, p4 = (P[quads[:, k]] for k in range(4))
    cross_a, cross_b = np.cross(p2 - p1, p3 - p1), np.cross(p4 - p1, p3 - p1)
    dot = np.einsum("ij,ij->i", cross_a, cross_b)
    return dot > -1e-6 * np.sqrt(np.einsum("ij,ij->i", cross_a, cross_a) * np.einsum("ij,ij->i", cross_b, cross_b))


@pytest.mark.parametrize("seed", range(4))
def test_quad_flip_test_block_by_block_matches_the_whole_array_one(monkeypatch, seed):
    """Whatever block a quad falls in, and wherever a concave or degenerate one sits."""
    from addon.blender import mesh_io

    monkeypatch.setattr(mesh_io, "_QUAD_BLOCK", 7)
    rng = np.random.default_rng(seed)
    n_quads = 50
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    P = np.concatenate([square + rng.normal(0, 0.05, (4, 3)) + [2.0 * q, 0, 0] for q in range(n_quads)])
    quads = np.arange(4 * n_quads).reshape(-1, 4)
    polygons = [quads[q] for q in range(n_quads)] + [np.array([0, 1, 5])]  # and a triangle
    corner_verts = np.concatenate(polygons)
    sizes = np.array([len(p) for p in polygons])
    assert not _may_flip_reference(P, quads).any()
    assert not mesh_io._quads_blender_flips(P, corner_verts, sizes)
    for q in rng.choice(n_quads, 6, replace=False):
        bent, moved = P.copy(), 4 * q + rng.choice([1, 3])
        if rng.random() < 0.5:  # the second or fourth corner pulled across the 1-3 diagonal: concave
            bent[moved] = 0.3 * bent[moved] + 0.7 * bent[8 * q + 4 - moved]
        else:  # or just across it: near the decision
            middle = 0.5 * (bent[4 * q] + bent[4 * q + 2])
            bent[moved] = middle + 1e-9 * (bent[8 * q + 4 - moved] - middle)
        assert _may_flip_reference(bent, quads).sum() == 1
        assert mesh_io._quads_blender_flips(bent, corner_verts, sizes)


def _blender_triangulated_topology(obj):
    """The core's topology of ``obj``'s polygons with Blender's own loop triangles (read here,
    not through Lapis' mesh_io): what every operator's result on a quad mesh must match."""
    from addon.core import MeshTopology

    me = obj.data
    me.calc_loop_triangles()
    corners = np.empty(len(me.loops), dtype=np.int64)
    me.loops.foreach_get("vertex_index", corners)
    sizes = np.empty(len(me.polygons), dtype=np.int64)
    me.polygons.foreach_get("loop_total", sizes)
    triangles = np.empty(3 * len(me.loop_triangles), dtype=np.int64)
    me.loop_triangles.foreach_get("vertices", triangles)
    faces = np.empty(len(me.loop_triangles), dtype=np.int64)
    me.loop_triangles.foreach_get("polygon_index", faces)
    return MeshTopology(len(me.vertices), corners, sizes, triangles=triangles.reshape(-1, 3), triangle_face=faces)


@pytest.mark.parametrize("op, props", OPERATORS)
def test_fandisk_quads_every_operator_matches_the_core(scene, op, props):
    """A quad mesh with sharp features through each operator: finite, and the core's numbers on
    Blender's triangulation (polygon edges for the uniform Laplacian, loop triangles for the rest)."""
    from blender_fixtures import import_mesh

    from addon.core import curvature_by_kind, enhance
    from addon.core.clamped import smooth_clamped

    obj = import_mesh("fandisk_quads.obj")
    t = _blender_triangulated_topology(obj)
    before, after = _run_all_finite(obj, op, props)
    size = np.abs(before).max()
    if op == "lapis_curvature":
        area = props.get("area", "BARYCENTRIC").lower()
        expected, defined = curvature_by_kind(before, t, props["kind"], area=area, signed=props.get("signed", False))
        assert defined.sum() > 0.9 * len(before)
        np.testing.assert_allclose(_values(obj, props), expected, rtol=2e-5, atol=2e-5 * np.abs(expected).max())
        return
    method, clamp = props["method"], props.get("clamp_weights", False)
    if op == "lapis_smooth":
        expected = smooth_clamped(before, t, method, 10, 0.5, clamp_weights=clamp)
    elif clamp:
        from addon.core.enhancement import blend

        expected = blend(before, smooth_clamped(before, t, method, 10, 0.5, clamp_weights=True), 2.0)
    else:
        expected = enhance(before, t, method, 10, 2.0)
    assert np.abs(after - before).max() > 1e-4 * size
    np.testing.assert_allclose(after, expected, rtol=0, atol=1e-6 * size)


# -- NaN / inf, extreme scales, enormous parameters -----------------------------------------------------


@pytest.mark.parametrize("op, props", OPERATORS)
def test_nan_refused_with_count_untouched(scene, op, props):
    V, F = _bumpy()
    V[[1, 2]] = np.inf
    obj = add_mesh("NaN", V, F)
    before = positions(obj)
    with pytest.raises(RuntimeError, match="2 vertices with NaN or infinite"):
        getattr(bpy.ops.mesh, op)(**props)
    np.testing.assert_array_equal(positions(obj), before)


def _raw_mesh(name, V, corner_verts, face_sizes):
    """A selected, active object on a mesh made with no validation: polygons of any size."""
    mesh = bpy.data.meshes.new(name)
    set_polygons(mesh, V, corner_verts, face_sizes)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    for other in bpy.context.scene.objects:
        other.select_set(other is obj)
    bpy.context.view_layer.objects.active = obj
    return obj


@pytest.mark.parametrize("sizes", [[2, 4], [2, 3, 4], [2, 5]], ids=["three-per-polygon", "mixed", "other"])
@pytest.mark.parametrize("op, props", [OPERATORS[0], OPERATORS[4], OPERATORS[8]])
def test_polygons_with_two_corners_are_refused_untouched(scene, op, props, sizes):
    """An invalid mesh (a script can make one): refused with the object's name, even when its
    corner count alone looks like an all-triangle mesh's."""
    V = np.random.default_rng(3).random((sum(sizes), 3))
    obj = _raw_mesh("Broken", V, np.arange(sum(sizes)), sizes)
    before = positions(obj)
    with pytest.raises(RuntimeError, match="'Broken' is not a valid mesh: every polygon needs at least 3 corners"):
        getattr(bpy.ops.mesh, op)(**props)
    np.testing.assert_array_equal(positions(obj), before)
    assert not any(name.startswith(("mean", "gaussian")) for name in obj.data.attributes.keys())


@pytest.mark.parametrize("scale", [1e-7, 1e7])
def test_extreme_scales(scene, scale):
    V, F = _bumpy()
    unit = add_mesh("Unit", V, F)
    exponent = {"UNIFORM_MEAN": 1, "MEAN": -1, "GAUSSIAN": -2}
    ref = {}
    for kind in exponent:
        _run_all_finite(unit, "lapis_curvature", dict(kind=kind))
        ref[kind] = _values(unit, dict(kind=kind))
    unit.select_set(False)
    # Blender stores float32: scale the float32 positions themselves, so both meshes are exact copies
    big = add_mesh("Scaled", positions(unit) * scale, F)
    for kind, e in exponent.items():
        _run_all_finite(big, "lapis_curvature", dict(kind=kind))
        np.testing.assert_allclose(_values(big, dict(kind=kind)), ref[kind] * scale**e, rtol=2e-4,
                                   atol=1e-6 * np.abs(ref[kind]).max() * scale**e)
    before = positions(big)
    bpy.context.view_layer.objects.active = big
    _, after = _run_all_finite(big, "lapis_smooth", dict(method="COTAN"))
    assert 0 < np.abs(after - before).max() < 0.5 * scale


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
@pytest.mark.parametrize("scale, op, props, what", [
    (1e-20, "lapis_curvature", dict(kind="GAUSSIAN"), "Gaussian curvature"),  # K ~ 1/length²: 1e40
    (1e-39, "lapis_curvature", dict(kind="MEAN"), "Mean curvature"),  # (float32 subnormal corners)
    (1e-39, "lapis_principal_curvatures", dict(), "Principal curvature"),
])
def test_values_beyond_float_attributes_are_refused_not_stored_as_inf(scene, mode, scale, op, props, what):
    V, F = _bumpy()
    obj = add_mesh("Tiny", V * scale, F)
    names = set(obj.data.attributes.keys())
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    try:
        with pytest.raises(RuntimeError, match=f"'Tiny': {what} reaches .*beyond the 3.4e\\+38 a float attribute "
                                               "holds .*enlarge the mesh itself, its vertices' coordinates, or by "
                                               "scaling the object and then " + re.escape(
                                                   "bpy.ops.object.transform_apply(location=False, rotation=False, "
                                                   "scale=True); mesh left unchanged")):
            getattr(bpy.ops.mesh, op)(**props)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert set(obj.data.attributes.keys()) == names
    # A hundred times larger, every value fits (K ~ 1e37, mean and principal ~ 1e37).
    obj.data.vertices.foreach_set("co", (positions(obj) * 1e2).reshape(-1))
    obj.data.update()
    _run_all_finite(obj, op, props)


def test_the_flip_warning_offers_the_repair_that_can_work(monkeypatch):
    from types import SimpleNamespace
    from addon.operators import common
    from addon.operators.smooth import ENHANCE_CHANGE, flip_advice

    monkeypatch.setattr(common, "with_interface", lambda: True)  # (Blender's interface: keys and menus)

    def mesh(triangles, selected=None, undone=0):
        T = np.arange(3 * triangles).reshape(3, -1)
        return SimpleNamespace(topology=SimpleNamespace(corners_by_triangle_corner=T, n_triangles=triangles),
                               selected=np.ones(3 * triangles, bool) if selected is None else selected,
                               folds_undone=undone)

    targets = [mesh(1000), mesh(1000)]  # 2,000 triangles
    assert flip_advice(0, targets, ENHANCE_CHANGE) == ""
    few = flip_advice(20, targets, ENHANCE_CHANGE)
    assert few == ("; 20 triangles flipped: try 2-3 iterations of uniform smoothing; to see the folds: in Edit Mode, "
                   "Select > Sharp Edges with Sharpness 90°")
    many = flip_advice(21, targets, ENHANCE_CHANGE)  # above 1 %: uniform iterations do not repair them
    assert many.startswith("; 21 triangles flipped: undo (Ctrl+Z) and use a smaller Alpha or fewer Iterations, "
                           "or Enhance and Repair; ")
    # Edit Mode: the share is of the triangles around the selection (a review: 74 flipped of the ~400
    # there is no "few" because the mesh has 20,480).
    selection = np.zeros(3 * 1000, bool)
    selection[:100] = True  # a corner of 100 of the 1,000 triangles of each mesh (3 of 200: 1.5 %)
    assert flip_advice(3, [mesh(1000, selection), mesh(1000, selection)], ENHANCE_CHANGE).startswith(
        "; 3 triangles flipped: undo (Ctrl+Z)")
    # Uniform smoothing made them: undo, not uniform smoothing again...
    uniform = ("fewer Iterations or a smaller Step", "fewer iterations or a smaller step")
    assert flip_advice(1, targets, uniform, repair_hint=False).startswith(
        "; 1 triangle flipped: undo (Ctrl+Z) and use fewer Iterations or a smaller Step; ")
    # ...unless it was the repair: it turned folds back into line, and a few more finish it.
    repairing = [mesh(1000, undone=70), mesh(1000, undone=4)]
    assert flip_advice(14, repairing, uniform, repair_hint=False).startswith(
        "; 14 triangles flipped: 1-2 more iterations may repair them (this one turned 74 folded back into line); ")
    # Headless (a script, the batch script's log) no keys or menus: there is nothing to press. The
    # settings by their property identifiers, and the folds selected by the call the menu makes.
    monkeypatch.setattr(common, "with_interface", lambda: False)
    select = "; to select the folds: in Edit Mode, bpy.ops.mesh.edges_select_sharp(sharpness=math.radians(90))"
    assert flip_advice(21, targets, ENHANCE_CHANGE) == ("; 21 triangles flipped: use a smaller alpha or fewer "
                                                        "iterations, or bpy.ops.mesh.lapis_enhance_repair" + select)
    assert flip_advice(20, targets, ENHANCE_CHANGE) == ("; 20 triangles flipped: try 2-3 iterations of uniform "
                                                        "smoothing" + select)


def test_the_flip_warnings_way_to_see_the_folds_selects_them(scene):
    # The warning sends the user to Select > Sharp Edges with Sharpness 90°: it must select the
    # fold edges (faces more than 90° apart), the creases quality.creased_triangles counts.
    import bmesh
    import math
    from addon.core.primitives import grid_plane
    from addon.core.quality import creased_triangles
    from addon.core.topology import MeshTopology

    V, F = grid_plane(13, 13)
    V = np.asarray(V, dtype=np.float64)
    hinge = int(np.argmin(np.hypot(V[:, 0] - 0.5, V[:, 1] - 0.5)))
    beside = int(np.argmin(np.hypot(V[:, 0] - 5 / 12, V[:, 1] - 0.5)))
    V[hinge] += 1.6 * (V[beside] - V[hinge])  # pushed past its neighbor: a fold
    obj = add_mesh("Folded", V, F)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bpy.ops.mesh.select_mode(type="EDGE")
        bpy.ops.mesh.select_all(action="DESELECT")
        assert bpy.ops.mesh.edges_select_sharp(sharpness=math.radians(90)) == {"FINISHED"}
        bm = bmesh.from_edit_mesh(obj.data)
        selected = {frozenset(v.index for v in e.verts) for e in bm.edges if e.select}
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    t = MeshTopology.from_triangles(len(V), F)
    creased = np.flatnonzero(creased_triangles(V.astype(np.float32).astype(np.float64), t, np.arange(len(F))))
    assert len(selected) == 4 and len(creased) > 0

    def edges_of(f):
        return {frozenset((int(f[0]), int(f[1]))), frozenset((int(f[1]), int(f[2]))), frozenset((int(f[2]), int(f[0])))}

    # Every selected edge is one of the creased triangles', and every creased triangle has one.
    assert selected <= set().union(*(edges_of(f) for f in np.asarray(F)[creased]))
    assert all(edges_of(f) & selected for f in np.asarray(F)[creased])


def test_enormous_alpha_and_iterations_stay_finite_and_report_flips(scene, capfd):
    V, F = _bumpy()
    V = V + 0.03 * np.random.default_rng(3).standard_normal(V.shape)
    obj = add_mesh("Huge", V, F)
    _run_all_finite(obj, "lapis_enhance", dict(method="COTAN", alpha=1000.0, iterations=300))
    out = capfd.readouterr().out
    assert "triangles flipped: try 2-3 iterations of uniform smoothing" in out  # (3 of 320 triangles: under 1 %)
    _run_all_finite(obj, "lapis_smooth", dict(method="UNIFORM", iterations=5000))
    _run_all_finite(obj, "lapis_enhance", dict(method="UNIFORM", alpha=1000.0, iterations=1000, step=1.0))


# -- context: non-mesh active, no selection, Edit Mode with nothing selected, modifiers/shape keys ---------


def test_non_mesh_active_object_with_a_selected_mesh(scene):
    V, F = _bumpy()
    obj = add_mesh("Mesh", V, F)
    empty = bpy.data.objects.new("Empty", None)
    scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty
    empty.select_set(True)
    before, after = _run_all_finite(obj, "lapis_smooth", {})
    assert not np.array_equal(before, after)


def test_no_selection_disables_the_buttons(scene):
    V, F = _bumpy()
    obj = add_mesh("Mesh", V, F, select=False)
    bpy.context.view_layer.objects.active = None
    for op, _ in OPERATORS:
        assert not getattr(bpy.ops.mesh, op).poll()
    bpy.context.view_layer.objects.active = obj  # active but unselected: the selection decides
    assert not bpy.ops.mesh.lapis_smooth.poll()
    obj.select_set(True)
    assert bpy.ops.mesh.lapis_smooth.poll()


def _refused_in_edit_mode_untouched(obj, op, props, match):
    """Operator ``op`` refuses (an error matching ``match``) and ``obj``, in Edit Mode, keeps its positions."""
    obj.update_from_editmode()
    before = positions(obj)
    with pytest.raises(RuntimeError, match=match):
        getattr(bpy.ops.mesh, op)(**props)
    obj.update_from_editmode()
    np.testing.assert_array_equal(positions(obj), before)


@pytest.mark.parametrize("op, props", [o for o in OPERATORS if o[0] != "lapis_curvature"])
def test_edit_mode_with_nothing_selected_is_refused_untouched(scene, op, props):
    V, F = _bumpy()
    obj = add_mesh("Edit", V, F)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    _refused_in_edit_mode_untouched(obj, op, props, "No vertices selected")
    bpy.ops.object.mode_set(mode="OBJECT")


@pytest.mark.parametrize("op, props", [o for o in OPERATORS if o[0] != "lapis_curvature"])
def test_multi_object_edit_mode_leaves_out_objects_with_nothing_selected(scene, op, props):
    # B (loose vertices, nothing selected) is not part of the edit, as for Blender's Smooth
    # Vertices: its lack of faces refused the whole call, A included. Two all unselected: refused.
    import bmesh

    V, F = _bumpy()
    a = add_mesh("A", V, F)
    b = add_mesh("B", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [])
    a.select_set(True)
    bpy.context.view_layer.objects.active = a
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        edit = bmesh.from_edit_mesh(b.data)
        for v in edit.verts:
            v.select = False
        bmesh.update_edit_mesh(b.data)
        a.update_from_editmode()
        before = positions(a)
        assert getattr(bpy.ops.mesh, op)(**props) == {"FINISHED"}
        a.update_from_editmode()
        assert not np.array_equal(positions(a), before)
        bpy.ops.mesh.select_all(action="DESELECT")  # (both objects)
        _refused_in_edit_mode_untouched(a, op, props, "No vertices selected")
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def test_loose_edges_beside_faces_are_named_and_make_no_neighbours(scene, capfd):
    from addon.core import MeshTopology, uniform_mean_curvature

    V, F = _bumpy()
    mesh = bpy.data.meshes.new("Wire")
    far = len(V) // 2
    mesh.from_pydata(V.tolist(), [(0, far)], F.tolist())  # one wire edge between two face vertices
    obj = bpy.data.objects.new("Wire", mesh)
    scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    assert bpy.ops.mesh.lapis_curvature(kind="UNIFORM_MEAN") == {"FINISHED"}
    out = capfd.readouterr().out
    assert "'Wire' has 1 loose edge (in no face): Lapis uses the faces' edges only" in out
    expected, _ = uniform_mean_curvature(positions(obj), MeshTopology.from_triangles(len(V), F))
    np.testing.assert_allclose(attribute(obj, "mean_curvature_uniform"), expected.astype(np.float32), rtol=1e-6)
    plain = add_mesh("Plain", V, F)
    bpy.ops.object.select_all(action="DESELECT")
    plain.select_set(True)
    bpy.ops.mesh.lapis_curvature(kind="UNIFORM_MEAN")
    assert "loose edge" not in capfd.readouterr().out


@pytest.mark.parametrize("mode", ["OBJECT", "EDIT"])
def test_a_face_using_a_vertex_twice_is_no_loose_edge(scene, capfd, mode):
    # Its a-a edge is counted by Blender but is no edge of Lapis' faces: that difference was
    # reported as "1 loose edge", which Select Loose does not find.
    V, F = _bumpy()
    F = F.copy()
    F[0, 1] = F[0, 0]
    obj = _raw_mesh("Repeated", V, F.reshape(-1), [3] * len(F))
    obj.data.update(calc_edges=True)
    if mode == "EDIT":
        bpy.ops.object.mode_set(mode="EDIT")
    try:
        assert bpy.ops.mesh.lapis_smooth() == {"FINISHED"}
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert "loose edge" not in capfd.readouterr().out


def test_modifiers_and_shape_keys_warn(scene, capfd):
    V, F = _bumpy()
    obj = add_mesh("Mod", V, F)
    obj.modifiers.new("Subsurf", "SUBSURF")
    obj.shape_key_add(name="Basis")
    _run_all_finite(obj, "lapis_smooth", {})
    out = capfd.readouterr().out
    assert "has shape keys" in out and "has modifiers" not in out  # (the cage moves, as Blender's tools)
    bpy.ops.mesh.lapis_curvature(kind="MEAN")
    out = capfd.readouterr().out
    assert "has modifiers: Lapis used the mesh without them (use_evaluated=True uses them)" in out  # (headless)
    assert "has shape keys: Lapis used the basis shape" in out
    # With Modifiers reads the evaluated mesh, keys mixed in: not "the basis shape".
    obj.modifiers.remove(obj.modifiers["Subsurf"])  # (it changes the vertex count: refused there)
    bpy.ops.mesh.lapis_curvature(kind="MEAN", use_evaluated=True)
    out = capfd.readouterr().out
    assert "has shape keys: Lapis used the evaluated mesh, the shape keys mixed in at their values " \
           "(use_evaluated)" in out
    assert "basis shape" not in out and "has modifiers" not in out


def test_refusal_in_one_object_is_bit_exact_with_undo_stack(scene):
    V, F = _bumpy()
    good = add_mesh("Good", V, F)
    bad_V = V.copy()
    bad_V[3] = np.nan
    add_mesh("Bad", bad_V, F)
    good.select_set(True)
    bpy.ops.ed.undo_push(message="start")
    before = positions(good)
    with pytest.raises(RuntimeError, match="'Bad'"):
        run(bpy.ops.mesh.lapis_enhance, method="COTAN")
    np.testing.assert_array_equal(positions(bpy.context.scene.objects["Good"]), before)


def test_smoothing_that_undoes_a_fold_reports_no_flip(scene, capfd):
    # A scan's folded triangles, turned back into line by smoothing, were counted as flipped
    # ("2 triangles flipped: try 2 iterations of uniform smoothing" after a smoothing that removed
    # the fold).
    from addon.core import MeshTopology, count_flipped_triangles
    from addon.core.primitives import grid_plane

    V, F = grid_plane(10, 10)
    V[55] += 1.6 * (V[56] - V[55])  # pushed past its neighbor: two of its triangles fold over
    obj = add_mesh("Folded", V, F)
    assert bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=2) == {"FINISHED"}
    assert count_flipped_triangles(V, positions(obj), MeshTopology.from_triangles(len(V), F)) == 2  # (orientation)
    out = capfd.readouterr().out
    assert "Smoothed 100 vertices of 'Folded'" in out and "flipped" not in out
    # (folds made are still reported: test_enormous_alpha_and_iterations_stay_finite_and_report_flips)


# -- what to do, worded for the interface or for a script ---------------------------------------------------


def _script_calls(message):
    """The bpy calls a headless message advises, in order (``bpy.ops.mesh.select_loose()`` ...)."""
    return re.findall(r"bpy\.ops\.\w+\.\w+\([^()]*\)", message)


def _warning_of(out, words):
    return next(line for line in out.splitlines() if line.startswith("Warning: ") and words in line)


def test_headless_the_defect_warnings_give_the_calls_that_select_or_fix_the_defect(scene, capfd, monkeypatch):
    """Without Blender's interface (``--background``, the bpy module: a pipeline's script) a menu
    path helps nobody: the warnings name the operator calls instead, and those calls select the
    vertices the warning is about, or fix the defect so that it is not warned about again."""
    import bmesh
    from addon.operators import common

    def selected_after(obj, calls):
        bpy.context.view_layer.objects.active = obj
        bpy.ops.object.mode_set(mode="EDIT")
        try:
            bpy.ops.mesh.select_mode(type="VERT")
            bpy.ops.mesh.select_all(action="DESELECT")
            for call in calls:
                assert eval(call, {"bpy": bpy}) == {"FINISHED"}, call
            return {v.index for v in bmesh.from_edit_mesh(obj.data).verts if v.select}
        finally:
            bpy.ops.object.mode_set(mode="OBJECT")

    def only(obj):
        for other in bpy.context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        bpy.context.view_layer.objects.active = obj

    # A fin (an edge of three faces): its edge's two vertices are selected.
    V, F, (a, b) = _with_fin(*_bumpy())
    fin = add_mesh("Fin", V, F)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}
    warning = _warning_of(capfd.readouterr().out, "non-manifold edge")
    assert "Select >" not in warning and "untick" not in warning
    calls = _script_calls(warning)
    assert calls == ["bpy.ops.mesh.select_non_manifold(extend=False, use_boundary=False)"]
    assert selected_after(fin, calls) == {a, b}
    # A bow-tie vertex: selected by the same call.
    V, F, shared, unused = _bowtie()
    bowtie = add_mesh("Bowtie", V, F)
    only(bowtie)
    assert bpy.ops.mesh.lapis_smooth() == {"FINISHED"}
    warning = _warning_of(capfd.readouterr().out, "bow-tie vert")
    assert shared in selected_after(bowtie, _script_calls(warning))
    # A loose edge: its two vertices.
    V, F = _bumpy()
    mesh = bpy.data.meshes.new("Wire")
    far = len(V) // 2
    mesh.from_pydata(V.tolist(), [(0, far)], F.tolist())
    wire = bpy.data.objects.new("Wire", mesh)
    scene.collection.objects.link(wire)
    only(wire)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}
    warning = _warning_of(capfd.readouterr().out, "loose edge")
    assert _script_calls(warning) == ["bpy.ops.mesh.select_mode(type='EDGE')", "bpy.ops.mesh.select_loose()"]
    assert selected_after(wire, _script_calls(warning)) == {0, far}
    # Faces wound inward: the calls turn them outward, and the warning is gone.
    V, F = _bumpy()
    inward = add_mesh("Inward", V, np.asarray(F)[:, ::-1])
    only(inward)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", signed=True) == {"FINISHED"}
    warning = _warning_of(capfd.readouterr().out, "wound inward")
    calls = _script_calls(warning)
    assert calls == ["bpy.ops.mesh.select_all(action='SELECT')", "bpy.ops.mesh.normals_make_consistent(inside=False)"]
    selected_after(inward, calls)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", signed=True) == {"FINISHED"}
    assert "wound inward" not in capfd.readouterr().out
    # With the interface, the menus and the tick boxes, as before.
    monkeypatch.setattr(common, "with_interface", lambda: True)
    only(fin)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}
    warning = _warning_of(capfd.readouterr().out, "non-manifold edge")
    assert ("(to see them: in Edit Mode, Select > Select All by Trait > Non Manifold, and on an open mesh untick "
            "Boundaries in its panel)") in warning and "bpy.ops" not in warning
    only(wire)
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN") == {"FINISHED"}
    assert "(in Edit Mode's edge select mode, Select > Select All by Trait > Loose Geometry shows them)" in _warning_of(
        capfd.readouterr().out, "loose edge")
    V, F = _bumpy()
    only(add_mesh("Inward", V, np.asarray(F)[:, ::-1]))
    assert bpy.ops.mesh.lapis_curvature(kind="MEAN", signed=True) == {"FINISHED"}
    assert "(to fix them: in Edit Mode, select all, then Mesh > Normals > Recalculate Outside)" in _warning_of(
        capfd.readouterr().out, "wound inward")


def test_the_directions_helper_words_advice_for_the_interface_or_a_script(monkeypatch):
    from addon.operators import common

    monkeypatch.setattr(common, "with_interface", lambda: True)
    assert common.directions("untick With Modifiers", "call with use_evaluated=False") == "untick With Modifiers"
    monkeypatch.setattr(common, "with_interface", lambda: False)
    assert common.directions("untick With Modifiers", "call with use_evaluated=False") == \
        "call with use_evaluated=False"
    monkeypatch.undo()
    assert common.with_interface() is not bpy.app.background and not common.with_interface()  # (tests: headless)


def test_with_modifiers_refusals_say_how_to_leave_the_modifiers_out(scene, monkeypatch):
    from addon.operators import common

    obj = add_mesh("Sub", *_bumpy())
    obj.modifiers.new("Subsurf", "SUBSURF")
    with pytest.raises(RuntimeError, match=re.escape("its modifiers change the vertex count (162 to ") + ".*"
                       + re.escape("apply them first (bpy.ops.object.modifier_apply), or call with "
                                   "use_evaluated=False")):
        bpy.ops.mesh.lapis_curvature(kind="MEAN", use_evaluated=True)
    monkeypatch.setattr(common, "with_interface", lambda: True)
    with pytest.raises(RuntimeError, match="apply them first, or untick With Modifiers"):
        bpy.ops.mesh.lapis_curvature(kind="MEAN", use_evaluated=True)

"""MeshTopology: triangulation of polygons, polygon edges, boundary, non-manifold, valence."""

import numpy as np
import pytest

from addon.core import MeshTopology, uniform_mean_curvature
from addon.core.laplace import uniform_laplacian
from reference import Reference, fan_triangulate


def quad_grid(nx, ny):
    """(V, quads) of an nx × ny vertex grid in z = 0, quads counter-clockwise."""
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    V = np.stack((x, y, np.zeros_like(x)), -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    idx = lambda a, b: (a * ny + b).reshape(-1)  # noqa: E731
    Q = np.stack((idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)), 1)
    return V, Q


def test_quad_is_split_from_first_to_third_corner():
    t = MeshTopology.from_polygons(4, [[0, 1, 2, 3]])
    assert t.triangles.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert t.triangle_face.tolist() == [0, 0]
    # and with an arbitrary corner order, the split follows the polygon's own first corner
    t = MeshTopology.from_polygons(4, [[2, 3, 0, 1]])
    assert t.triangles.tolist() == [[2, 3, 0], [2, 0, 1]]


def test_ngon_fan_and_mixed_face_sizes():
    polys = [[0, 1, 2], [0, 2, 3, 4], [4, 3, 5, 6, 7]]
    t = MeshTopology.from_polygons(8, polys)
    assert t.triangles.tolist() == fan_triangulate(polys).tolist()
    assert t.triangle_face.tolist() == [0, 1, 1, 2, 2, 2]
    assert t.n_faces == 3 and t.n_triangles == 6
    assert t.face_offsets.tolist() == [0, 3, 7]


def test_quad_grid_edges_are_polygon_edges_not_diagonals():
    nx, ny = 6, 5
    V, Q = quad_grid(nx, ny)
    t = MeshTopology.from_polygons(len(V), Q)
    expected_edges = nx * (ny - 1) + ny * (nx - 1)
    assert len(t.edges) == expected_edges
    assert np.all(t.edges[:, 0] < t.edges[:, 1])
    # every edge is axis-aligned with unit length: no diagonal was added
    lengths = np.linalg.norm(V[t.edges[:, 0]] - V[t.edges[:, 1]], axis=1)
    np.testing.assert_array_equal(lengths, 1.0)
    interior = ~t.boundary_vertices
    assert np.all(t.valence[interior] == 4)
    assert t.boundary_vertices.sum() == 2 * (nx + ny) - 4
    # the triangle soup of the same quads does have the diagonals
    tt = MeshTopology.from_triangles(len(V), t.triangles)
    assert len(tt.edges) == expected_edges + (nx - 1) * (ny - 1)


def test_uniform_laplacian_on_quads_uses_four_neighbours():
    V, Q = quad_grid(5, 5)
    rng = np.random.default_rng(3)
    V = V + rng.normal(scale=0.1, size=V.shape)
    t = MeshTopology.from_polygons(len(V), Q)
    L, defined = uniform_laplacian(V, t)
    assert defined.all()
    c = 2 * 5 + 2  # interior vertex (2,2)
    nbrs = [c - 5, c + 5, c - 1, c + 1]
    np.testing.assert_allclose(L[c], V[nbrs].mean(axis=0) - V[c], rtol=0, atol=1e-15)
    # a triangulated copy would average six neighbors and give something else
    Lt, _ = uniform_laplacian(V, MeshTopology.from_triangles(len(V), t.triangles))
    assert np.linalg.norm(Lt[c] - L[c]) > 1e-3


def test_fandisk_quads_against_reference(fandisk):
    V, P = fandisk
    assert {len(p) for p in P} == {4}
    t = MeshTopology.from_polygons(len(V), P)
    ref = Reference(V, P)
    assert not t.boundary_vertices.any() and not t.nonmanifold_vertices.any()
    assert len(t.edges) == ref.edge_count.nnz
    np.testing.assert_array_equal(t.valence, ref.degree)
    # Euler characteristic of a closed sphere-like quad mesh
    assert len(V) - len(t.edges) + len(P) == 2
    H_U, defined = uniform_mean_curvature(V, t)
    assert defined.all()
    scale = np.abs(H_U).max()
    assert np.max(np.abs(H_U - ref.H_uniform(V))) <= 1e-12 * scale


def test_boundary_of_hemisphere(hemisphere):
    V, P = hemisphere
    t = MeshTopology.from_polygons(len(V), P)
    b = t.boundary_vertices
    n_boundary_edges = int((t.edge_face_count == 1).sum())
    assert b.sum() == n_boundary_edges > 0  # one closed loop: as many vertices as edges
    assert not t.nonmanifold_vertices.any()
    # the cap is cut at z ≈ 0.098: boundary vertices are the lowest ones
    assert V[b, 2].max() < V[~b, 2].min() + 1e-9
    assert np.array_equal(t.fixed_vertices, b)


def test_nonmanifold_and_unreferenced():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [9, 9, 9]], float)
    t = MeshTopology.from_triangles(len(V), [[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    counts = dict(zip(map(tuple, t.edges.tolist()), t.edge_face_count.tolist()))
    assert counts[(0, 1)] == 3
    assert t.nonmanifold_vertices.tolist() == [True, True, False, False, False, False]
    assert t.referenced_vertices.tolist() == [True] * 5 + [False]
    assert t.fixed_vertices.all()
    s = t.summary()
    assert s["nonmanifold_vertices"] == 2 and s["unreferenced_vertices"] == 1
    assert all(isinstance(v, int) for v in s.values())


def test_is_closed_only_when_every_edge_has_two_polygons(hemisphere):
    tetrahedron = [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]
    assert MeshTopology.from_triangles(4, tetrahedron).is_closed
    assert not MeshTopology.from_triangles(4, tetrahedron[:3]).is_closed  # a boundary
    V, P = hemisphere
    assert not MeshTopology.from_polygons(len(V), P).is_closed
    fin = tetrahedron + [[0, 1, 4]]  # a third polygon on edge (0, 1)
    assert not MeshTopology.from_triangles(5, fin).is_closed
    assert not MeshTopology.from_polygons(4, []).is_closed


@pytest.mark.parametrize("build", ["triangles", "polygons", "explicit"])
def test_the_topology_keeps_its_own_read_only_arrays(build):
    """A caller editing its face array afterwards must not change a built topology (and the
    tables cached from it) unseen; and the topology's arrays cannot be edited."""
    F = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]], dtype=np.int64)
    if build == "triangles":
        t = MeshTopology.from_triangles(4, F)
    elif build == "polygons":
        t = MeshTopology(4, F.reshape(-1), np.full(4, 3, dtype=np.int64))
    else:
        t = MeshTopology(4, F.reshape(-1), np.full(4, 3), triangles=F, triangle_face=np.arange(4))
    edges = t.edges.copy()
    F[0] = [3, 2, 1]
    assert t.triangles[0].tolist() == [0, 1, 2] and t.corner_verts[:3].tolist() == [0, 1, 2]
    np.testing.assert_array_equal(t.edges, edges)
    for table in (t.triangles, t.corner_verts, t.face_sizes, t.triangle_face):
        with pytest.raises(ValueError, match="read-only"):
            table[0] = 0


def test_whole_float_face_sizes_work_and_fractional_ones_are_refused():
    assert MeshTopology(3, [0, 1, 2], np.array([3.0])).n_triangles == 1
    with pytest.raises(ValueError, match="whole"):
        MeshTopology(3, [0, 1, 2], np.array([2.5]))


def test_repeated_vertex_in_polygon_gives_no_self_edge():
    t = MeshTopology.from_polygons(4, [[0, 1, 1, 2], [0, 2, 3]])
    assert np.all(t.edges[:, 0] != t.edges[:, 1])


def test_empty_and_vertices_only():
    t = MeshTopology.from_polygons(0, [])
    assert t.triangles.shape == (0, 3) and t.edges.shape == (0, 2)
    assert t.fixed_vertices.shape == (0,)
    t = MeshTopology.from_polygons(4, [])
    assert t.fixed_vertices.all() and (t.valence == 0).all()


@pytest.mark.parametrize(
    "n, corners, sizes, message",
    [
        (3, [0, 1], [2], "at least 3"),
        (3, [0, 1, 2], [4], "corner"),
        (3, [0, 1, 3], [3], "outside"),
        (3, [0, -1, 2], [3], "outside"),
    ],
)
def test_invalid_connectivity_raises(n, corners, sizes, message):
    with pytest.raises(ValueError, match=message):
        MeshTopology(n, corners, sizes)


def test_explicit_triangulation():
    t = MeshTopology(4, [0, 1, 2, 3], [4], triangles=[[1, 2, 3], [1, 3, 0]], triangle_face=[0, 0])
    assert t.triangles.tolist() == [[1, 2, 3], [1, 3, 0]]
    assert len(t.edges) == 4  # still the polygon's edges
    with pytest.raises(ValueError, match="triangle_face"):
        MeshTopology(4, [0, 1, 2, 3], [4], triangles=[[1, 2, 3], [1, 3, 0]])


def test_held_bytes_counts_every_kept_buffer_once():
    from addon.core.fans import fan_walk
    from addon.core.laplace import corner_plan
    from addon.core.primitives import torus

    V, F = torus(24, 12)
    t = MeshTopology.from_triangles(len(V), F)
    own = [t.corner_verts, t.face_sizes, t.face_offsets, t.triangle_face]  # triangles: a view of corner_verts
    assert np.shares_memory(t.triangles, t.corner_verts)
    assert t.held_bytes() == sum(a.nbytes for a in own)
    edges, counts, keys = t.edges, t.edge_face_count, t.half_edges_by_edge[0]
    walk, plan = fan_walk(t), corner_plan(t)
    grown = t.held_bytes() - sum(a.nbytes for a in own)
    # At least the tables reachable through tuples, lists, dicts and plain objects:
    assert grown >= edges.nbytes + counts.nbytes + keys.nbytes + walk.single.nbytes + sum(
        corners.nbytes for _, corners in walk.tables) + sum(rows.nbytes for _, _, rows in plan.chunks)
    # ... and no more than every array in the cache counted in full, views included.
    def every_array(item, seen):
        if isinstance(item, np.ndarray):
            return item.nbytes
        if id(item) in seen:
            return 0
        seen.add(id(item))
        if isinstance(item, dict):
            return sum(every_array(v, seen) for v in item.values())
        if isinstance(item, (list, tuple)):
            return sum(every_array(v, seen) for v in item)
        return every_array(vars(item), seen) if hasattr(item, "__dict__") else 0
    assert grown <= every_array([t.recalled(name) for name in t.table_names()], set())


@pytest.mark.parametrize("scattered", [True, False], ids=["scattered", "generated order"])
@pytest.mark.parametrize("packed_bits, bucket_bits", [(63, 0), (30, 3), (25, 8), (22, 11)])
def test_half_edge_keys_sort_whether_packed_bucketed_or_argsorted(monkeypatch, packed_bits, bucket_bits, scattered):
    """Past 63 bits (meshes above about 1M vertices) the sort works in buckets, or argsorts:
    the same sorted keys, and the same corners (ascending among equal keys), every way. Fewer
    bits are allowed here so that a small mesh takes each way (11 bucket bits: more than its
    10-bit vertex indices have, so it argsorts; a generated mesh's order argsorts too)."""
    from addon.core import topology as topology_module
    from addon.core.primitives import torus

    V, F = torus(40, 25)  # 1000 vertices: 10-bit indices; 6000 corners: 13 bits
    if scattered:  # as a scan's vertices and triangles may come
        rng = np.random.default_rng(3)
        F = rng.permutation(len(V))[F][rng.permutation(len(F))]
    topo = MeshTopology.from_triangles(len(V), F)
    a = topo.corner_verts
    b = a[topo.next_corner]
    keys = np.minimum(a, b) << topo._edge_key_bits | np.maximum(a, b)
    descents = np.count_nonzero(keys[1:] < keys[:-1]) / len(keys)
    assert descents > topology_module._ORDERED_DESCENTS if scattered else descents < topology_module._ORDERED_DESCENTS
    order = np.lexsort((np.arange(len(keys)), keys))  # independent reference: by key, then corner
    reference = MeshTopology.from_triangles(len(V), F)  # the packed sort
    reference.edges  # noqa: B018
    monkeypatch.setattr(topology_module, "_PACKED_BITS", packed_bits)
    assert max(0, 2 * topo._edge_key_bits + int(len(keys)).bit_length() - packed_bits) == bucket_bits
    sorted_keys, corner = topo.half_edges_by_edge
    np.testing.assert_array_equal(sorted_keys, keys[order])
    np.testing.assert_array_equal(corner, order)
    np.testing.assert_array_equal(topo.edges, reference.edges)
    np.testing.assert_array_equal(topo.edge_face_count, reference.edge_face_count)


@pytest.mark.parametrize("triangles, message", [
    (np.arange(12).reshape(3, 4), r"shape \(m,3\), not \(3, 4\)"),   # quads: from_polygons
    (np.arange(6).reshape(3, 2), r"shape \(m,3\), not \(3, 2\)"),
    (np.arange(16).reshape(4, 4), r"shape \(m,3\), not \(4, 4\)"),
    ([[0, 1.9, 2.9]], "whole vertex indices"),
])
def test_triangles_of_another_shape_or_not_whole_indices_are_refused(triangles, message):
    # They were reshaped to (-1, 3) and truncated: unrelated triangles, silently.
    with pytest.raises(ValueError, match=message):
        MeshTopology.from_triangles(20, triangles)


def test_whole_float_indices_and_empty_triangle_lists_still_work():
    t = MeshTopology.from_triangles(3, np.array([[0.0, 1.0, 2.0]]))
    np.testing.assert_array_equal(t.triangles, [[0, 1, 2]])
    assert MeshTopology.from_triangles(3, []).n_triangles == 0
    assert MeshTopology.from_triangles(3, np.zeros((0, 3), int)).n_triangles == 0
    with pytest.raises(ValueError, match="whole vertex indices"):
        MeshTopology.from_polygons(4, [[0, 1, 2, 3.5]])


def test_a_fractional_index_is_named_in_the_refusal():
    with pytest.raises(ValueError, match=r"not values like np.float64\(2.5\)|not values like 2.5"):
        MeshTopology.from_triangles(5, [[0, 1, 2.5]])


def test_boolean_triangles_are_refused():
    # np.ones((1, 3), bool) was read as the triangle [1, 1, 1].
    with pytest.raises(ValueError, match=r"^triangles must hold whole vertex indices, not booleans \(True and False "
                                         r"would be read as vertices 1 and 0"):
        MeshTopology.from_triangles(3, np.ones((1, 3), bool))


@pytest.mark.parametrize("n, error, message", [
    (42.9, TypeError, r"^n_vertices must be a whole number, not 42.9 \(float\)$"),  # was read as 42
    (42.0, TypeError, r"^n_vertices must be a whole number, not 42.0 \(float\)$"),
    (True, TypeError, r"^n_vertices must be a whole number, not True$"),
    (-1, ValueError, r"^n_vertices must be 0 or more, not -1$"),  # was numpy's "negative dimensions"
])
def test_a_vertex_count_that_is_no_count_is_refused(n, error, message):
    with pytest.raises(error, match=message):
        MeshTopology.from_triangles(n, np.zeros((0, 3), int)).fixed_vertices
    assert MeshTopology.from_triangles(np.int64(3), [[0, 1, 2]]).n_vertices == 3


def test_an_object_array_of_whole_indices_is_taken_and_other_objects_are_named():
    # An object array of ints was refused as "not values like 0".
    t = MeshTopology.from_triangles(4, np.array([[0, 1, 2], [0, 2, 3.0]], dtype=object))
    np.testing.assert_array_equal(t.triangles, [[0, 1, 2], [0, 2, 3]])
    with pytest.raises(ValueError, match=r"^triangles must hold whole vertex indices, not values like None \(NoneType\)$"):
        MeshTopology.from_triangles(4, [[0, 1, None]])
    with pytest.raises(ValueError, match=r"not values like 2.5 \(float\)$"):
        MeshTopology.from_triangles(4, np.array([[0, 1, 2.5]], dtype=object))
    with pytest.raises(ValueError, match=r"not values like np.str_\('0'\) \(dtype <U1\)$|not values like '0' \(dtype <U1\)$"):
        MeshTopology.from_triangles(4, [["0", "1", "2"]])
    with pytest.raises(ValueError, match=r"^triangles must be an array of vertex indices, not rows of different lengths"):
        MeshTopology.from_triangles(4, [[0, 1, 2], [0, 1]])


def test_polygons_from_any_iterable():
    # A generator failed with "object of type 'generator' has no len()".
    polygons = [[0, 1, 2, 3], [3, 2, 4]]
    t = MeshTopology.from_polygons(5, (p for p in polygons))
    np.testing.assert_array_equal(t.face_sizes, [4, 3])
    np.testing.assert_array_equal(t.corner_verts, MeshTopology.from_polygons(5, polygons).corner_verts)
    with pytest.raises(TypeError, match=r"^polygons must be an iterable of vertex-index sequences, one per polygon .*"
                                        r"not of int64 \(a flat list of indices\?"):
        MeshTopology.from_polygons(5, np.array([0, 1, 2, 3]))
    with pytest.raises(TypeError, match=r"^polygons must be an iterable of vertex-index sequences.* not int$"):
        MeshTopology.from_polygons(5, 4)


def test_triangle_face_must_name_a_polygon_per_triangle():
    # Neither its length nor its range was checked.
    quad = dict(triangles=[[1, 2, 3], [1, 3, 0]])
    with pytest.raises(ValueError, match=r"^triangle_face has 1 entry for 2 triangles: it needs one polygon index per "
                                         r"triangle$"):
        MeshTopology(4, [0, 1, 2, 3], [4], triangle_face=[0], **quad)
    for faces, bad in (([0, 1], 1), ([0, -1], -1)):
        with pytest.raises(ValueError, match=rf"^triangle_face refers to polygon {bad}, but the polygons are numbered "
                                             r"0 to 0$"):
            MeshTopology(4, [0, 1, 2, 3], [4], triangle_face=faces, **quad)


def test_an_index_outside_the_vertices_is_named():
    with pytest.raises(ValueError, match=r"^a polygon refers to vertex 5, outside the 3 vertices \(indices 0 to 2\)$"):
        MeshTopology.from_triangles(3, [[0, 1, 5]])
    with pytest.raises(ValueError, match=r"^a triangle refers to vertex -1, outside the 4 vertices"):
        MeshTopology(4, [0, 1, 2, 3], [4], triangles=[[0, 1, 2], [0, 2, -1]], triangle_face=[0, 0])

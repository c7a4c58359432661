"""Core robustness: bow-tie vertices, orientation, coincident vertices, clamped cotan weights (no bpy)."""

import os

import numpy as np
import pytest

from addon.core import MeshTopology, curvature_by_kind, smooth
from addon.core import clamped, manifold
from addon.core.enhancement import blend
from addon.core.manifold import RobustTopology
from addon.core.primitives import icosphere
from addon.core.quality import count_flipped_triangles


def _two_spheres_touching():
    """Two icospheres; the second's top vertex is replaced by the first's bottom vertex (a bow-tie)."""
    V, F = icosphere(2)
    V2 = V + [0.0, 0.0, -2.0]
    top, bottom = int(np.argmax(V2[:, 2])), int(np.argmin(V[:, 2]))
    F2 = F + len(V)
    F2[F2 == top + len(V)] = bottom
    return np.vstack([V, V2]), np.vstack([F, F2]), bottom, top + len(V)


def _double_cone():
    """Two closed cones sharing apex 0 (each a pyramid over a hexagon, capped)."""
    k = 6
    ring = np.stack([np.cos(np.arange(k) * 2 * np.pi / k), np.sin(np.arange(k) * 2 * np.pi / k)], axis=1)
    V = [[0, 0, 0]]
    V += [[x, y, 1.0] for x, y in ring] + [[0, 0, 1.0]]  # 1..6 ring up, 7 cap center
    V += [[x, y, -1.0] for x, y in ring] + [[0, 0, -1.0]]  # 8..13 ring down, 14 cap center
    F = []
    for i in range(k):
        a, b = 1 + i, 1 + (i + 1) % k
        F += [[0, a, b], [7, b, a]]
        a, b = 8 + i, 8 + (i + 1) % k
        F += [[0, b, a], [14, a, b]]
    return np.array(V, float), np.array(F)


def test_no_defects_on_a_clean_sphere():
    V, F = icosphere(3)
    t = MeshTopology.from_triangles(len(V), F)
    s = manifold.defect_summary(V, t)
    assert s["bowtie_vertices"] == s["inconsistent_edges"] == s["coincident_triangles"] == 0
    assert (manifold.fans_per_vertex(t) == 1).all()


def test_bowtie_between_two_spheres():
    V, F, shared, unused = _two_spheres_touching()
    t = MeshTopology.from_triangles(len(V), F)
    bow = manifold.bowtie_vertices(t)
    assert np.flatnonzero(bow).tolist() == [shared]
    assert manifold.fans_per_vertex(t)[shared] == 2
    assert manifold.fans_per_vertex(t)[unused] == 0
    # not a non-manifold *edge*: the core alone does not see it
    assert not t.fixed_vertices[shared]
    assert manifold.fixed_vertex_mask(t)[shared]


def test_double_cone_apex_is_a_bowtie():
    V, F = _double_cone()
    t = MeshTopology.from_triangles(len(V), F)
    assert np.flatnonzero(manifold.bowtie_vertices(t)).tolist() == [0]
    assert manifold.inconsistent_edge_count(t) == 0


def test_bowtie_of_two_open_fans_and_of_quads():
    # two triangles touching at one vertex (boundary anyway) and two quads touching at a corner
    V = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]
    t = MeshTopology.from_triangles(5, [[0, 1, 2], [0, 3, 4]])
    assert np.flatnonzero(manifold.bowtie_vertices(t)).tolist() == [0]
    t = MeshTopology.from_polygons(7, [[0, 1, 2, 3], [0, 4, 5, 6]])
    assert np.flatnonzero(manifold.bowtie_vertices(t)).tolist() == [0]
    del V


def test_robust_topology_fixes_bowties_everywhere():
    V, F, shared, _ = _two_spheres_touching()
    rng = np.random.default_rng(1)
    V = V * (1 + 0.05 * rng.standard_normal((len(V), 1)))
    t = RobustTopology(len(V), F.reshape(-1), np.full(len(F), 3))
    assert t.fixed_vertices[shared]
    for method in ("UNIFORM", "COTAN"):
        out = smooth(V, t, method, 5, 0.5)
        np.testing.assert_array_equal(out[shared], V[shared])
        assert not np.array_equal(out, V)
    for kind in ("UNIFORM_MEAN", "MEAN", "GAUSSIAN"):
        values, defined = curvature_by_kind(V, t, kind)
        assert not defined[shared] and values[shared] == 0.0 and np.isfinite(values).all()
    assert t.summary()["bowtie_vertices"] == 1


def test_inconsistent_orientation_counted():
    V, F = icosphere(2)
    F = F.copy()
    F[[4, 10]] = F[[4, 10], ::-1]  # two faces flipped; if not adjacent each has 3 bad edges
    t = MeshTopology.from_triangles(len(V), F)
    shared = len(set(map(tuple, np.sort(F[[4, 10]][:, [[0, 1], [1, 2], [2, 0]]], axis=2).reshape(-1, 2).tolist())))
    expected = 6 if shared == 6 else 4
    assert manifold.inconsistent_edge_count(t) == expected
    # flipping a whole component is consistent again
    t = MeshTopology.from_triangles(len(V), icosphere(2)[1][:, ::-1])
    assert manifold.inconsistent_edge_count(t) == 0


def test_orientation_does_not_change_unsigned_results():
    V, F = icosphere(2)
    V = V * (1 + 0.05 * np.random.default_rng(2).standard_normal((len(V), 1)))
    G = F.copy()
    G[::3] = G[::3, ::-1]
    a, b = MeshTopology.from_triangles(len(V), F), MeshTopology.from_triangles(len(V), G)
    assert manifold.inconsistent_edge_count(b) > 0
    for kind in ("MEAN", "GAUSSIAN", "UNIFORM_MEAN"):
        np.testing.assert_allclose(curvature_by_kind(V, a, kind)[0], curvature_by_kind(V, b, kind)[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(smooth(V, a, "COTAN", 3), smooth(V, b, "COTAN", 3), rtol=1e-12, atol=1e-12)


def test_coincident_vertices_make_curvature_undefined():
    V, F = icosphere(2)
    V = np.vstack([V, V[0]])  # vertex n duplicates vertex 0
    n = len(V) - 1
    # replace one triangle at vertex 0 by two: one of them has a zero-length edge (0, n)
    i = int(np.flatnonzero((F == 0).any(axis=1))[0])
    a, b, c = np.roll(F[i], -int(np.flatnonzero(F[i] == 0)[0]))
    F = np.vstack([np.delete(F, i, axis=0), [[0, b, c], [0, n, b]]])
    t = MeshTopology.from_triangles(len(V), F)
    bad = manifold.coincident_vertices(V, t)
    assert bad[0] and bad[n] and bad[b] and bad.sum() == 3
    for kind in ("MEAN", "GAUSSIAN"):
        values, defined = manifold.robust_curvature(V, t, kind)
        assert not defined[bad].any() and (values[bad] == 0).all() and np.isfinite(values).all()
    values, defined = manifold.robust_curvature(V, t, "UNIFORM_MEAN")  # no angles: only the usual rules
    np.testing.assert_array_equal(defined, curvature_by_kind(V, t, "UNIFORM_MEAN")[1])
    assert manifold.defect_summary(V, t)["coincident_triangles"] == 1


def test_all_coincident_triangle():
    t = MeshTopology.from_triangles(3, [[0, 1, 2]])
    assert manifold.coincident_vertices(np.zeros((3, 3)), t).all()


def test_empty_topology():
    t = MeshTopology.from_triangles(4, np.zeros((0, 3), int))
    assert not manifold.bowtie_vertices(t).any()
    assert manifold.inconsistent_edge_count(t) == 0
    assert len(manifold.coincident_vertices(np.zeros((4, 3)), t)) == 4


def test_bowtie_detection_is_vectorised_and_scales():
    import time

    V, F = icosphere(6)  # 41k vertices
    t = MeshTopology.from_triangles(len(V), F)
    start = time.perf_counter()
    assert not manifold.bowtie_vertices(t).any()
    assert time.perf_counter() - start < 5.0


# -- clamped cotan weights --------------------------------------------------------------------


def test_edge_weights_match_the_corner_sums():
    V, F = icosphere(2)
    V = V * (1 + 0.1 * np.random.default_rng(3).standard_normal((len(V), 1)))
    t = MeshTopology.from_triangles(len(V), F)
    edges, w = clamped.cotan_edge_weights(V, t)
    # W(v) = Σ_i w_i from the core equals the per-edge sums
    from addon.core.laplace import cotan_laplacian_terms, triangle_geometry

    _, W = cotan_laplacian_terms(V, t.triangles, triangle_geometry(V, t.triangles))
    Wv = np.bincount(edges[:, 0], w, len(V)) + np.bincount(edges[:, 1], w, len(V))
    np.testing.assert_allclose(Wv, W, rtol=1e-12, atol=1e-12)


def test_clamping_changes_nothing_without_negative_weights():
    V, F = icosphere(3)
    t = MeshTopology.from_triangles(len(V), F)
    assert clamped.negative_weight_edges(V, t) == 0
    a = smooth(V, t, "COTAN", 5, 0.5)
    b = clamped.smooth_cotan_clamped(V, t, 5, 0.5)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)


def test_clamped_smoothing_keeps_invariants():
    V, F = icosphere(2)
    rng = np.random.default_rng(4)
    V = V + 0.08 * rng.standard_normal(V.shape)  # many obtuse triangles
    t = MeshTopology.from_triangles(len(V), F)
    assert clamped.negative_weight_edges(V, t) > 0
    out = clamped.smooth_clamped(V, t, "COTAN", 20, 0.5, clamp_weights=True)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(clamped.smooth_clamped(V + 5.0, t, "COTAN", 20, 0.5, clamp_weights=True),
                               out + 5.0, atol=1e-9)
    assert np.array_equal(clamped.smooth_clamped(V, t, "UNIFORM", 3, clamp_weights=True),
                          smooth(V, t, "UNIFORM", 3))


def test_clamped_smoothing_keeps_boundary_and_weights():
    from addon.core.primitives import grid_plane

    V, F = grid_plane(8, jitter=0.2)
    V = V.copy()
    V[:, 2] = 0.1 * np.sin(3 * V[:, 0])
    t = MeshTopology.from_triangles(len(V), F)
    pinned = np.zeros(len(V))
    out = clamped.smooth_cotan_clamped(V, t, 5, 0.5, weights=pinned)
    np.testing.assert_array_equal(out, V)
    out = clamped.smooth_cotan_clamped(V, t, 5, 0.5)
    np.testing.assert_array_equal(out[t.boundary_vertices], V[t.boundary_vertices])


def test_clamped_enhancement_of_the_bunny_as_documented(bunny_case):
    """docs/robustness.md: on the bunny (10 iterations, alpha 2) clamping flips more triangles, not fewer."""
    V, P, t, ref = bunny_case
    C = ref.cotan_matrix(V)  # the independent reference's cot α + cot β per edge (both directions)
    negative = int((C.data < 0).sum()) // 2
    assert clamped.negative_weight_edges(V, t) == negative == 2141  # (the count docs/robustness.md quotes)
    exact = blend(V, smooth(V, t, "COTAN", 10, 0.5), 2.0)
    clamp = blend(V, clamped.smooth_cotan_clamped(V, t, 10, 0.5), 2.0)
    assert np.isfinite(clamp).all()
    assert count_flipped_triangles(V, exact, t) <= 3
    assert 5 <= count_flipped_triangles(V, clamp, t) <= 40


@pytest.mark.parametrize("method", ["UNIFORM", "COTAN"])
def test_extreme_scales_scale_correctly(method):
    V, F = icosphere(2)
    V = V * (1 + 0.05 * np.random.default_rng(5).standard_normal((len(V), 1)))
    t = MeshTopology.from_triangles(len(V), F)
    H, _ = curvature_by_kind(V, t, "MEAN")
    K, _ = curvature_by_kind(V, t, "GAUSSIAN")
    HU, _ = curvature_by_kind(V, t, "UNIFORM_MEAN")
    S = smooth(V, t, method, 3)
    for s in (1e-7, 1e7):
        np.testing.assert_allclose(curvature_by_kind(V * s, t, "MEAN")[0], H / s, rtol=1e-9)
        np.testing.assert_allclose(curvature_by_kind(V * s, t, "GAUSSIAN")[0], K / s**2, rtol=1e-6, atol=1e-9 / s**2)
        np.testing.assert_allclose(curvature_by_kind(V * s, t, "UNIFORM_MEAN")[0], HU * s, rtol=1e-9)
        np.testing.assert_allclose(smooth(V * s, t, method, 3), S * s, rtol=1e-9, atol=1e-12 * s)
        assert not manifold.coincident_vertices(V * s, t).any()


def _fan_meshes():
    from addon.core.primitives import grid_plane, icosphere, torus
    from conftest import DATA_DIR
    from reference import read_obj

    yield "bunny", MeshTopology.from_triangles(*_count_and_faces(read_obj(os.path.join(DATA_DIR, "bunny.obj"))))
    yield "hemisphere", MeshTopology.from_triangles(*_count_and_faces(read_obj(os.path.join(DATA_DIR,
                                                                                         "hemisphere.obj"))))
    V, F = icosphere(2)
    yield "two spheres touching at a vertex", MeshTopology.from_triangles(
        2 * len(V) - 1, np.concatenate((F, np.where(F == 0, 0, F + len(V) - 1))))
    V, F = torus(16, 8)
    rng = np.random.default_rng(4)
    holes = F[rng.random(len(F)) > 0.15]
    yield "torus with random holes", MeshTopology.from_triangles(len(V), holes)
    flipped = holes.copy()
    flipped[::7] = flipped[::7, ::-1]
    yield "torus with flipped faces", MeshTopology.from_triangles(len(V), flipped)
    V, F = grid_plane(6, 6)
    yield "grid with a duplicated face", MeshTopology.from_triangles(len(V), np.concatenate((F, F[:3])))
    # Vertices with more corners than the lockstep walk takes (fans.LOCKSTEP_DEGREES).
    k = 100
    ring = 1 + np.arange(k)
    cone = np.stack((np.zeros(k, dtype=np.int64), ring, np.roll(ring, -1)), axis=1)  # apex 0
    closed_cone = np.concatenate((cone, np.stack((np.full(k, k + 1), np.roll(ring, -1), ring), axis=1)))
    yield "closed cone of 100 sides", MeshTopology.from_triangles(k + 2, closed_cone)
    other = np.where(closed_cone == 0, 0, closed_cone + k + 1)
    yield "two cones touching at the apex", MeshTopology.from_triangles(2 * k + 3, np.concatenate((closed_cone, other)))
    # Polygons that repeat a vertex (next to itself, and across the polygon): odd corners.
    V, F = grid_plane(5, 5)
    polygons = [list(f) for f in F[2:]] + [[F[0][0], F[0][0], F[0][1], F[0][2]], [F[1][0], F[1][1], F[1][0], F[1][2]]]
    yield "polygons repeating a vertex", MeshTopology.from_polygons(len(V), polygons)


def _count_and_faces(mesh):
    V, polygons = mesh
    return len(V), np.asarray(polygons, dtype=np.int64)


@pytest.mark.parametrize("name, topo", list(_fan_meshes()), ids=lambda x: x if isinstance(x, str) else "")
def test_fast_fan_count_agrees_with_connected_components(name, topo):
    from addon.core.manifold import _general_fans, fans_per_vertex

    everything = np.ones(topo.n_vertices, dtype=bool)
    fans = fans_per_vertex(topo)
    np.testing.assert_array_equal(fans, _general_fans(topo, everything))
    if name in ("two spheres touching at a vertex", "two cones touching at the apex"):
        assert fans[0] == 2 and (fans[1:] == 1).all()
    if name == "closed cone of 100 sides":
        assert (fans == 1).all()


def test_robust_topology_is_public_and_pins_a_bow_tie():
    from addon.core import RobustTopology, gaussian_curvature
    from addon.core.primitives import icosphere

    V, F = icosphere(1)
    # two spheres touching at vertex 0: the second's copy of it welded to the first's
    W = np.vstack((V, V[1:] * [1, 1, -1] + [0, 0, 2 * V[0, 2]]))
    G = np.where(F == 0, 0, F + len(V) - 1)
    t = RobustTopology.from_triangles(len(W), np.vstack((F, G[:, ::-1])))
    K, defined = gaussian_curvature(W, t)
    assert t.fixed_vertices[0] and not defined[0] and defined.sum() == len(W) - 1


def test_public_helpers_refuse_positions_that_do_not_fit_the_topology():
    # They skipped check_finite: V[:10] for a 162-vertex sphere made all 320 triangles
    # "coincident" (the gathers clip to the last row); all-NaN positions gave weights of 0.
    V, F = icosphere(2)
    t = MeshTopology.from_triangles(len(V), F)
    nan = np.full_like(V, np.nan)
    for call in (manifold.coincident_triangles, manifold.coincident_vertices, manifold.defect_summary,
                 clamped.cotan_edge_weights, clamped.negative_weight_edges):
        with pytest.raises(ValueError, match=r"^positions have 10 rows but the topology has 162 vertices$"):
            call(V[:10], t)
        with pytest.raises(ValueError, match=r"^162 vertices have NaN or infinite coordinates; fix or delete them first$"):
            call(nan, t)
    assert manifold.defect_summary(V, t)["coincident_triangles"] == 0
    assert clamped.negative_weight_edges(V, t) == 0

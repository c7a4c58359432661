"""The Laplacians' public helpers (addon/core/laplace.py): what they refuse, with which message.

Their values are tested through the curvatures and smoothers that use them (test_curvature.py,
test_smoothing.py); here, the checks that keep a raw triangle array, another mesh's geometry or
positions that do not fit from being read silently (the kernels' gathers clip indices).
"""

import numpy as np
import pytest

from addon.core import MeshTopology
from addon.core.laplace import cotan_laplacian_terms, laplace_beltrami, triangle_geometry, vertex_areas
from addon.core.primitives import icosphere


@pytest.fixture(scope="module")
def sphere():
    V, F = icosphere(2)
    return V, F, MeshTopology.from_triangles(len(V), F)


def test_triangle_geometry_refuses_indices_outside_the_positions(sphere):
    # F + 500 was accepted: every corner clipped to the last vertex, all areas 0.
    V, F, _ = sphere
    with pytest.raises(ValueError, match=r"^a triangle refers to vertex 661, outside the 162 vertices \(indices 0 to 161\)$"):
        triangle_geometry(V, F + 500)
    with pytest.raises(ValueError, match=r"^a triangle refers to vertex -1, outside the 162 vertices"):
        triangle_geometry(V, F - 1)
    with pytest.raises(ValueError, match=r"^triangles must have shape \(m,3\), not \(320, 2\)$"):
        triangle_geometry(V, F[:, :2])
    with pytest.raises(ValueError, match="1 vertex has NaN or infinite coordinates"):
        triangle_geometry(np.where(np.arange(len(V))[:, None] == 7, np.nan, V), F)
    np.testing.assert_allclose(triangle_geometry(V, F).double_area.sum() / 2, 4 * np.pi, rtol=0.03)


def test_vertex_areas_refuse_a_vertex_count_or_geometry_that_does_not_fit(sphere):
    # n = 10 gave numpy's broadcast error; another mesh's geometry its bincount error.
    V, F, _ = sphere
    g = triangle_geometry(V, F)
    with pytest.raises(ValueError, match=r"^a triangle refers to vertex 161, outside the 10 vertices \(indices 0 to 9\)$"):
        vertex_areas(10, F, g)
    V1, F1 = icosphere(1)
    with pytest.raises(ValueError, match=r"^the geometry has 80 triangles but the triangle array has 320: pass the "
                                         r"TriangleGeometry of these positions and triangles"):
        vertex_areas(len(V), F, triangle_geometry(V1, F1))
    with pytest.raises(TypeError, match=r"^n must be a whole number, not 162.0 \(float\)$"):
        vertex_areas(162.0, F, g)
    A = vertex_areas(len(V) + 2, F, g)  # vertices no triangle uses have no area
    assert A.shape == (164,) and (A[-2:] == 0).all()
    np.testing.assert_allclose(A[:-2].sum(), g.double_area.sum() / 2, rtol=1e-14)


def test_laplace_beltrami_refuses_another_meshs_geometry(sphere):
    V, F, t = sphere
    V1, F1 = icosphere(1)
    with pytest.raises(ValueError, match=r"^the geometry has 80 triangles but the topology has 320"):
        laplace_beltrami(V, t, geometry=triangle_geometry(V1, F1))
    L, A, defined = laplace_beltrami(V, t, geometry=triangle_geometry(V, F))
    np.testing.assert_allclose(L, laplace_beltrami(V, t)[0], rtol=0, atol=1e-12)


def test_cotan_laplacian_terms_refuse_positions_the_triangles_do_not_fit(sphere):
    # V[:10] with the sphere's triangles: numpy's bincount error.
    V, F, _ = sphere
    with pytest.raises(ValueError, match=r"^a triangle refers to vertex 161, outside the 10 vertices"):
        cotan_laplacian_terms(V[:10], F, None)
    V1, F1 = icosphere(1)
    with pytest.raises(ValueError, match=r"^the geometry has 80 triangles but the triangle array has 320"):
        cotan_laplacian_terms(V, F, triangle_geometry(V1, F1))
    S, W = cotan_laplacian_terms(V, F, None)
    assert S.shape == (162, 3) and (W > 0).all()
    np.testing.assert_array_equal(S, cotan_laplacian_terms(V, F, triangle_geometry(V, F))[0])


def test_positions_that_are_not_real_numbers_are_refused_clearly(sphere):
    # numpy's own errors came out: "ufunc 'isfinite' not supported" for None or objects, and its
    # "inhomogeneous shape" for ragged rows; complex positions lost their imaginary parts with a
    # ComplexWarning.
    from addon.core.laplace import check_finite

    V, F, t = sphere
    for bad, message in ((V.astype(object), r"not Python objects \(dtype object: None or other non-numbers"),
                         ([[1.0, 2.0, None]] * len(V), r"not Python objects"),
                         (V + 1j, r"not complex numbers \(complex128; V.real if their imaginary parts are 0\)"),
                         (V.astype(str), r"not values of dtype <U")):
        with pytest.raises(TypeError, match=r"^positions must be real numbers, " + message):
            check_finite(bad, t)
    with pytest.raises(ValueError, match=r"^positions must be an \(n,3\) array of numbers, not rows of different lengths$"):
        check_finite([[0.0, 0.0, 0.0], [1.0, 0.0]])
    X = check_finite(V.astype(np.float32).tolist(), t)  # lists and float32 are fine
    assert X.dtype == np.float64 and X.shape == V.shape
    assert check_finite(V, t) is V  # (already contiguous float64: no copy)


def test_a_triangle_array_for_a_topology_is_refused_with_how_to_make_one(sphere):
    # mean_curvature(V, F) raised AttributeError: 'numpy.ndarray' object has no attribute 'n_vertices'.
    from addon.core import count_flipped_triangles, enhance, mean_curvature, smooth, smooth_implicit, smooth_taubin
    from addon.core.clamped import cotan_edge_weights
    from addon.core.implicit_smoothing import is_closed_oriented
    from addon.core.laplace import check_finite
    from addon.core.manifold import coincident_triangles, connected_parts, defect_summary
    from addon.core.smoothing import movable_weights

    V, F, _ = sphere
    message = (r"^topology must be a MeshTopology, e.g. MeshTopology.from_triangles\(len\(V\), F\), "
               r"not ndarray$")
    for call in (lambda: check_finite(V, F), lambda: mean_curvature(V, F), lambda: smooth(V, F, "COTAN"),
                 lambda: smooth(V, F, "UNIFORM"), lambda: enhance(V, F), lambda: smooth_taubin(V, F),
                 lambda: smooth_implicit(V, F), lambda: laplace_beltrami(V, F), lambda: cotan_edge_weights(V, F),
                 lambda: count_flipped_triangles(V, V, F), lambda: coincident_triangles(V, F),
                 lambda: defect_summary(V, F), lambda: connected_parts(F), lambda: is_closed_oriented(F),
                 lambda: movable_weights(F)):
        with pytest.raises(TypeError, match=message):
            call()
    with pytest.raises(TypeError, match="not list$"):
        check_finite(V, F.tolist())


def _random_triangles(rng, count):
    """``(V (3·count,3), F (count,3))`` triangles from fat to needle-thin (shares of ``ℓ⁴`` from
    1 down to 1e-14), far from the origin or near it."""
    p = rng.standard_normal((count, 3, 3))
    thinness = 10.0 ** rng.uniform(-7, 1, count)
    along = rng.uniform(-0.5, 1.5, count)[:, None]
    p[:, 2] = p[:, 0] + (p[:, 1] - p[:, 0]) * along + thinness[:, None] * rng.standard_normal((count, 3))
    p += rng.standard_normal((count, 1, 3)) * 10.0 ** rng.uniform(-1, 2, (count, 1, 1))
    return p.reshape(-1, 3), np.arange(3 * count).reshape(-1, 3)


def _exact_squared_double_areas(V, F):
    """``|e_1 × e_2|²`` in exact rational arithmetic from the float64 edge vectors."""
    from fractions import Fraction

    e1 = V[F[:, 0]] - V[F[:, 2]]
    e2 = V[F[:, 1]] - V[F[:, 0]]
    out = []
    for a, b in zip(e1, e2):
        a, b = [Fraction(float(x)) for x in a], [Fraction(float(x)) for x in b]
        c = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
        out.append(float(sum(x * x for x in c)))
    return np.array(out)


def test_areas_from_the_corner_dot_products_are_exact_to_rounding():
    # The kernels take |e1 × e2|² from the dot products (Lagrange's identity) where that is
    # exact to rounding and from the cross product on thinner triangles: against exact
    # arithmetic, every area is as close as the cross product's own (which alone was used).
    from addon.core.laplace import IDENTITY_TRUSTED_SHARE, Workspace, _cross_products, _triangle_geometry_soa

    rng = np.random.default_rng(5)
    V, F = _random_triangles(rng, 3000)
    X, T = np.ascontiguousarray(V.T), np.ascontiguousarray(F.T)
    g = _triangle_geometry_soa(X, T, Workspace(), normals=False)
    assert g.normal is None
    exact = _exact_squared_double_areas(V, F)
    squared = g.raw_double_area**2
    longest = np.max(g.sq_len, axis=1)
    share = exact / longest**2
    assert share.min() < 1e-12 and share.max() > 0.1  # (needles and fat triangles both)
    trusted = share >= 2 * IDENTITY_TRUSTED_SHARE
    assert 0.1 < trusted.mean() < 0.9
    relative = np.abs(squared - exact) / exact
    assert relative[trusted].max() < 1e-12
    e = g.edge_vectors
    cross = _cross_products(e[1], e[2], np.empty((3, len(F))), np.empty(len(F)))
    cross_relative = np.abs((cross**2).sum(axis=0) - exact) / exact
    thinner = share < IDENTITY_TRUSTED_SHARE / 2
    # Below the share, the cross product's own numbers (summed in another order: to rounding).
    np.testing.assert_allclose(squared[thinner], (cross**2).sum(axis=0)[thinner], rtol=1e-14)
    assert (relative[thinner] <= cross_relative[thinner] * 1.01 + 1e-15).all()
    with_normals = _triangle_geometry_soa(X, T, Workspace())
    np.testing.assert_array_equal(with_normals.raw_double_area, g.raw_double_area)
    np.testing.assert_array_equal(with_normals.normal.T, cross)


def test_a_triangles_area_does_not_depend_on_the_block_it_is_computed_in():
    # A block of fat triangles takes the dot products' areas wholesale; a block with one needle
    # decides triangle by triangle: the same bits either way (the kernels' results must not
    # depend on how the triangles are cut into blocks or threads).
    from addon.core.laplace import Workspace, _triangle_geometry_soa

    rng = np.random.default_rng(8)
    V, F = _random_triangles(rng, 2000)
    X, T = np.ascontiguousarray(V.T), np.ascontiguousarray(F.T)
    whole = _triangle_geometry_soa(X, T, Workspace(), normals=False)
    for size in (1, 7, 64, 333):
        pieces = [_triangle_geometry_soa(X, T[:, s:s + size], Workspace(), normals=False).raw_double_area.copy()
                  for s in range(0, T.shape[1], size)]
        np.testing.assert_array_equal(np.concatenate(pieces), whole.raw_double_area)
        np.testing.assert_array_equal(
            np.concatenate([_triangle_geometry_soa(X, T[:, s:s + size], Workspace(), normals=False).cot.T
                            for s in range(0, T.shape[1], size)], axis=1), whole.cot.T)


def test_a_triangles_area_is_the_same_on_every_kernel_path():
    # The identity-or-cross-product choice compares with the longest edge²: taken from the squared
    # lengths (Voronoi areas, triangle_geometry) it rounded otherwise than from the dot products
    # (barycentric sums, the smoothers), so triangles at the limit got other bits on each path.
    from addon.core.laplace import IDENTITY_TRUSTED_SHARE, Workspace, _triangle_geometry_soa

    rng = np.random.default_rng(3)
    count = 200_000  # (about 1 in 10,000 lands where the two roundings disagree)
    # Caps (base 1, the longest edge; height h, apex near 180°): s = (2A)² / ℓ⁴ = h², straddling
    # the limit by 1e-12.
    s = IDENTITY_TRUSTED_SHARE * (1 + 1e-12 * rng.uniform(-1, 1, count))
    p = np.zeros((count, 3, 3))
    p[:, 1, 0] = 1.0
    p[:, 2, 0] = 0.5
    p[:, 2, 1] = np.sqrt(s)
    q, _ = np.linalg.qr(rng.standard_normal((count, 3, 3)))
    p = np.einsum("tij,tkj->tki", q, p) + rng.standard_normal((count, 1, 3))
    V, F = p.reshape(-1, 3), np.arange(3 * count).reshape(-1, 3)
    X, T = np.ascontiguousarray(V.T), np.ascontiguousarray(F.T)
    with_lengths = _triangle_geometry_soa(X, T, Workspace(), lengths=True)
    without = _triangle_geometry_soa(X, T, Workspace(), lengths=False, normals=False)
    np.testing.assert_array_equal(with_lengths.raw_double_area, without.raw_double_area)
    np.testing.assert_array_equal(with_lengths.cot, without.cot)
    np.testing.assert_array_equal(with_lengths.valid, without.valid)

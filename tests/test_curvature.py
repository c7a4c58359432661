"""Curvature accuracy: analytic surfaces, convergence, flat planes, the scipy reference, scaling, degeneracies."""

import numpy as np
import pytest

from addon.core import (
    MeshTopology,
    curvature_by_kind,
    gaussian_curvature,
    mean_curvature,
    principal_curvatures,
    uniform_mean_curvature,
)
from addon.core.primitives import grid_plane, icosphere, torus, torus_curvature, uv_sphere
from reference import rel_inf

AREAS = ("barycentric", "voronoi")


def topo(V, F):
    return MeshTopology.from_polygons(len(V), F)


def all_quantities(V, t):
    """Every per-vertex curvature output as ``{name: (values, defined)}``."""
    out = {"H_U": uniform_mean_curvature(V, t)}
    for a in AREAS:
        out[f"H_{a}"] = mean_curvature(V, t, area=a)
        out[f"Hs_{a}"] = mean_curvature(V, t, area=a, signed=True)
        out[f"K_{a}"] = gaussian_curvature(V, t, area=a)
    k1, k2, d = principal_curvatures(V, t)
    out["k1"], out["k2"] = (k1, d), (k2, d)
    return out


# --- analytic surfaces ---------------------------------------------------------------


@pytest.fixture(scope="module")
def icosphere5():
    V, F = icosphere(5)
    return V, topo(V, F)


def test_icosphere_voronoi_mean_and_gaussian(icosphere5):
    V, t = icosphere5
    H, dh = mean_curvature(V, t, area="voronoi", signed=True)
    K, dk = gaussian_curvature(V, t, area="voronoi")
    assert dh.all() and dk.all()
    assert np.median(np.abs(H - 1.0)) < 1e-3
    assert np.median(np.abs(K - 1.0)) < 1e-3
    assert np.all(H > 0)  # outward normals: convex → positive
    H_unsigned, _ = mean_curvature(V, t, area="voronoi")
    np.testing.assert_array_equal(H_unsigned, H)


def test_icosphere_radius_scaling(icosphere5):
    V, t = icosphere5
    r = 3.0
    H1, _ = mean_curvature(V, t, area="voronoi", signed=True)
    H3, _ = mean_curvature(r * V, t, area="voronoi", signed=True)
    K3, _ = gaussian_curvature(r * V, t, area="voronoi")
    np.testing.assert_allclose(H3 * r, H1, rtol=1e-12)
    assert np.median(np.abs(K3 * r * r - 1.0)) < 1e-3


def test_gauss_bonnet_closed_surfaces(icosphere5):
    """Σ K·A = 2π χ exactly (angle deficits telescope) with either area."""
    V, t = icosphere5
    from addon.core.laplace import triangle_geometry, vertex_areas

    g = triangle_geometry(V, t.triangles)
    for a in AREAS:
        K, _ = gaussian_curvature(V, t, area=a)
        A = vertex_areas(len(V), t.triangles, g, a)
        assert abs(np.sum(K * A) - 4 * np.pi) < 1e-9
        assert abs(A.sum() - 0.5 * g.double_area.sum()) < 1e-12  # both areas partition the surface
    Vt, Ft = torus(32, 12)
    Kt, _ = gaussian_curvature(Vt, topo(Vt, Ft), area="voronoi")
    gt = triangle_geometry(Vt, Ft)
    assert abs(np.sum(Kt * vertex_areas(len(Vt), Ft, gt, "voronoi"))) < 1e-9


def torus_errors(nu, nv, area="voronoi"):
    V, F = torus(nu, nv)
    t = topo(V, F)
    H_true, K_true = torus_curvature(V)
    H, dh = mean_curvature(V, t, area=area, signed=True)
    K, dk = gaussian_curvature(V, t, area=area)
    assert dh.all() and dk.all()
    eH = np.median(np.abs(H - H_true)) / np.abs(H_true).max()
    eK = np.median(np.abs(K - K_true)) / np.abs(K_true).max()
    return eH, eK


@pytest.fixture(scope="module")
def torus_convergence():
    return {area: [torus_errors(64 * 2**k * 2, 16 * 2**k * 2, area) for k in range(3)] for area in AREAS}


@pytest.mark.parametrize("area", AREAS)
def test_torus_accuracy_512x128(torus_convergence, area):
    eH, eK = torus_convergence[area][-1]  # 512 × 128
    assert eH < 1e-4
    assert eK < 2e-4


@pytest.mark.parametrize("area", AREAS)
def test_torus_second_order_convergence(torus_convergence, area):
    errs = np.array(torus_convergence[area])  # 128×32, 256×64, 512×128
    ratios = errs[:-1] / errs[1:]
    # error shrinks ~4× per doubling (h²); first-order would give 2×
    assert np.all(ratios > 3.5), ratios
    assert np.all(ratios < 4.6), ratios


def test_torus_signed_mean_and_principal_curvatures():
    V, F = torus(256, 64)
    t = topo(V, F)
    H_true, K_true = torus_curvature(V)
    k1, k2, d = principal_curvatures(V, t, area="voronoi")
    assert d.all() and np.all(k1 >= k2)
    # principal curvatures of the torus: 1/r around the tube, cos v / (R + r cos v) along it
    rho = np.hypot(V[:, 0], V[:, 1])
    cos_v = (rho - 2.0) / 0.5
    assert np.median(np.abs(k1 - 2.0)) < 1e-2
    assert np.median(np.abs(k2 - cos_v / (2.0 + 0.5 * cos_v))) < 1e-2
    # negative Gaussian curvature on the inner half, positive on the outer
    K, _ = gaussian_curvature(V, t, area="voronoi")
    clear = np.abs(cos_v) > 0.2
    np.testing.assert_array_equal(np.sign(K[clear]), np.sign(K_true[clear]))


def test_inward_winding_flips_signed_mean_curvature():
    V, F = icosphere(3)
    H_out, _ = mean_curvature(V, topo(V, F), area="voronoi", signed=True)
    H_in, _ = mean_curvature(V, topo(V, F[:, ::-1]), area="voronoi", signed=True)
    np.testing.assert_allclose(H_in, -H_out, rtol=1e-13)
    assert np.all(H_out > 0)


def test_uv_sphere_poles_and_body():
    V, F = uv_sphere(64, 32)
    t = topo(V, F)
    H, d = mean_curvature(V, t, area="voronoi", signed=True)
    K, _ = gaussian_curvature(V, t, area="voronoi")
    assert d.all()
    assert np.median(np.abs(H - 1)) < 1e-2 and np.median(np.abs(K - 1)) < 1e-2


def test_hemisphere_interior_analytic(hemisphere):
    V, P = hemisphere
    t = topo(V, P)
    b = t.boundary_vertices
    for area in AREAS:
        H, dh = mean_curvature(V, t, area=area, signed=True)
        K, dk = gaussian_curvature(V, t, area=area)
        np.testing.assert_array_equal(dh, ~b)
        np.testing.assert_array_equal(dk, ~b)
        assert np.all(H[b] == 0.0) and np.all(K[b] == 0.0)
        assert np.median(np.abs(H[~b] - 1.0)) < 1e-3
        assert np.median(np.abs(K[~b] - 1.0)) < 1e-3
    H, _ = mean_curvature(V, t, area="voronoi", signed=True)
    K, _ = gaussian_curvature(V, t, area="voronoi")
    assert np.abs(H[~b] - 1).max() < 5e-3 and np.abs(K[~b] - 1).max() < 5e-3
    H_U, du = uniform_mean_curvature(V, t)
    np.testing.assert_array_equal(du, ~b)


@pytest.mark.parametrize("jitter", [0.0, 0.24])
@pytest.mark.parametrize("tilted", [False, True])
def test_flat_planes_have_zero_curvature(jitter, tilted):
    V, F = grid_plane(24, 20, jitter=jitter, seed=7)
    assert np.all(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])[:, 2] > 0)  # no fold
    if tilted:  # a general plane, not just z = 0
        c, s = np.cos(0.7), np.sin(0.7)
        R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        V = V @ R.T + np.array([0.3, -2.0, 5.0])
    t = topo(V, F)
    interior = ~t.boundary_vertices
    for area in AREAS:
        H, dh = mean_curvature(V, t, area=area, signed=True)
        K, dk = gaussian_curvature(V, t, area=area)
        np.testing.assert_array_equal(dh, interior)
        np.testing.assert_array_equal(dk, interior)
        assert np.abs(H).max() < 1e-9
        assert np.abs(K).max() < 1e-9
    if jitter:
        # the irregular grid is a real test: its uniform Laplacian is not zero
        H_U, _ = uniform_mean_curvature(V, t)
        assert H_U[interior].max() > 1e-3


def test_quad_mesh_matches_its_explicit_triangulation():
    """A quad torus gives the same cotan/angle/area quantities as triangles (0,1,2),(0,2,3),
    but its uniform Laplacian sees 4 neighbors, not 6."""
    nu, nv = 48, 16
    V, _ = torus(nu, nv)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    idx = lambda a, b: ((a % nu) * nv + (b % nv)).reshape(-1)  # noqa: E731
    Q = np.stack((idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)), 1)
    T = np.concatenate((Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]))
    tq, tt = topo(V, Q), topo(V, T)
    for a in AREAS:
        np.testing.assert_allclose(
            mean_curvature(V, tq, a, True)[0], mean_curvature(V, tt, a, True)[0], rtol=1e-12
        )
        np.testing.assert_allclose(
            gaussian_curvature(V, tq, a)[0], gaussian_curvature(V, tt, a)[0], rtol=1e-12, atol=1e-12
        )
    assert np.all(tq.valence == 4) and np.all(tt.valence == 6)
    assert rel_inf(uniform_mean_curvature(V, tq)[0], uniform_mean_curvature(V, tt)[0]) > 1e-2
    # and the quad torus is still accurate
    H_true, _ = torus_curvature(V)
    assert np.median(np.abs(mean_curvature(V, tq, "voronoi", True)[0] - H_true)) < 5e-3


def test_fandisk_quads_defined_and_finite(fandisk):
    V, P = fandisk
    t = topo(V, P)
    for name, (val, d) in all_quantities(V, t).items():
        assert np.isfinite(val).all(), name
        assert d.all(), name


# --- against the independent scipy reference ----------------------------------------


@pytest.mark.parametrize(
    "name, ours, theirs",
    [
        ("H_U", lambda V, t: uniform_mean_curvature(V, t), lambda R, V: R.H_uniform(V)),
        ("H bary", lambda V, t: mean_curvature(V, t, "barycentric"), lambda R, V: R.H(V, "barycentric")),
        ("H voronoi", lambda V, t: mean_curvature(V, t, "voronoi"), lambda R, V: R.H(V, "voronoi")),
        (
            "H signed bary",
            lambda V, t: mean_curvature(V, t, "barycentric", signed=True),
            lambda R, V: R.H(V, "barycentric", signed=True),
        ),
        (
            "H signed voronoi",
            lambda V, t: mean_curvature(V, t, "voronoi", signed=True),
            lambda R, V: R.H(V, "voronoi", signed=True),
        ),
        ("K bary", lambda V, t: gaussian_curvature(V, t, "barycentric"), lambda R, V: R.K(V, "barycentric")),
        ("K voronoi", lambda V, t: gaussian_curvature(V, t, "voronoi"), lambda R, V: R.K(V, "voronoi")),
    ],
)
def test_bunny_against_reference(bunny_case, name, ours, theirs):
    V, _, t, R = bunny_case
    from addon.core.laplace import triangle_geometry

    assert triangle_geometry(V, t.triangles).valid.all()  # the reference assumes no degenerate triangle
    assert not t.fixed_vertices.any()
    val, defined = ours(V, t)
    ref = theirs(R, V)
    assert defined.all()
    assert rel_inf(val, ref) < 1e-10, name
    if not name.startswith("K"):
        # mean curvatures are well conditioned: also vertex by vertex
        assert np.all(np.abs(val - ref) <= 1e-10 * np.abs(ref) + 1e-300), name
    if "signed" in name:
        assert (val < 0).any() and (val > 0).any()  # the bunny has concave and convex parts


# --- units and scale -------------------------------------------------------------------


@pytest.fixture(scope="module")
def bumpy_sphere():
    V, F = icosphere(3)
    rng = np.random.default_rng(11)
    V = V * (1 + 0.05 * rng.standard_normal(len(V)))[:, None]
    return V, topo(V, F)


@pytest.mark.parametrize("s", [1e-7, 1e7, 2.0**-30, 3.7e5])
def test_extreme_scales(bumpy_sphere, s):
    V, t = bumpy_sphere
    base = all_quantities(V, t)
    scaled = all_quantities(V * s, t)
    power = {"H_U": -1}  # H_U ∝ s ; H, k ∝ 1/s ; K ∝ 1/s²
    for name, (val, d) in scaled.items():
        p = power.get(name, 2 if name.startswith("K") else 1)
        ref, dref = base[name]
        np.testing.assert_array_equal(d, dref)
        assert np.isfinite(val).all()
        assert rel_inf(val * s**p, ref) < 1e-9, name


def test_translation_far_from_origin(bumpy_sphere):
    V, t = bumpy_sphere
    for area in AREAS:
        H0, _ = mean_curvature(V, t, area)
        H1, _ = mean_curvature(V + 1000.0, t, area)
        assert rel_inf(H1, H0) < 1e-8


# --- degenerate input ------------------------------------------------------------------


def degenerate_cases():
    V, F = icosphere(1)
    n = len(V)
    cases = {}
    cases["empty"] = (np.zeros((0, 3)), [], np.zeros(0, bool))
    cases["vertices only"] = (np.random.default_rng(0).normal(size=(4, 3)), [], np.zeros(4, bool))
    cases["single triangle"] = (np.eye(3), [[0, 1, 2]], np.zeros(3, bool))
    cases["collinear triangle"] = (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), [[0, 1, 2]], np.zeros(3, bool))
    cases["zero-size triangle"] = (np.zeros((3, 3)), [[0, 1, 2]], np.zeros(3, bool))
    # unreferenced vertices (appended) and an isolated one at the origin — undefined there only
    Vu = np.vstack((V, [[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]))
    cases["unreferenced"] = (Vu, F, np.r_[np.ones(n, bool), False, False])
    # duplicate (coincident) vertices: two vertices of the closed sphere pushed together
    t = topo(V, F)
    a, b = t.edges[0]
    Vd = V.copy()
    Vd[b] = Vd[a]
    # Mean and Gaussian curvature: the vertices of the triangles with that zero-length edge have
    # meaningless angles and cotangents, so no value (uniform mean curvature has no angles).
    dd = np.ones(n, bool)
    dd[F[(F == a).any(1) & (F == b).any(1)].reshape(-1)] = False
    cases["coincident vertices"] = (Vd, F, dd)
    # a vertex flattened onto the segment of two neighbors (collinear, zero-area triangle): its
    # cotangents are infinite, so mean curvature leaves its corners undefined; the angle sum
    # (0, 0, π are the limits) keeps Gaussian curvature right.
    Vc = V.copy()
    tri = F[0]
    Vc[tri[0]] = 0.5 * (V[tri[1]] + V[tri[2]])
    dc = np.ones(n, bool)
    dc[tri] = False
    cases["collinear in closed mesh"] = (Vc, F, {"H": dc, "K": np.ones(n, bool)})
    # a closed mesh with one face duplicated: its three edges become non-manifold
    Fn = np.vstack((F, F[:1]))
    dn = np.ones(n, bool)
    dn[F[0]] = False
    cases["non-manifold edges"] = (V, Fn, dn)
    # a vertex whose every triangle is degenerate (its whole fan collapsed) has zero area
    Vz = V.copy()
    ring = np.unique(F[(F == 0).any(1)])
    Vz[ring] = Vz[0]
    cases["collapsed fan"] = (Vz, F, None)
    return cases


CASES = degenerate_cases()


@pytest.mark.parametrize("name", sorted(CASES))
def test_degenerate_input_finite_and_masked(name):
    V, P, expected_defined = CASES[name]
    t = topo(V, P)
    for qname, (val, d) in all_quantities(V, t).items():
        assert val.shape == (len(V),) and d.shape == (len(V),) and d.dtype == bool
        assert np.isfinite(val).all(), (name, qname)
        assert np.all(val[~d] == 0.0), (name, qname)  # undefined → 0.0, never NaN
        assert not d[t.fixed_vertices].any(), (name, qname)
        expected = expected_defined
        if isinstance(expected, dict):  # per quantity: K, or every other (mean, principal)
            expected = expected["K" if qname.startswith("K") else "H"]
        if expected is not None and qname != "H_U":
            np.testing.assert_array_equal(d, expected, err_msg=f"{name} {qname}")


def t_junction(offset=0.0):
    """A flat sheet with a T-junction: quad (a, v, b, c) has v on its edge a-b (a knife cut next
    door), split from its first corner into the zero-area (a, v, b) and (a, b, c). Returns
    ``(V, polygons, v)``; ``offset`` moves v off the segment by that much, away from the quad
    (where (a, v, b) is a proper thin triangle, not folded over (a, b, c))."""
    V = np.array([[0, 0, 0], [1, -offset, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0], [1, -1, 0], [0, -1, 0],
                  [2, -1, 0]], float)
    a, v, b, c, d, x, p, q = range(8)
    return V, [[a, v, b, c], [a, c, d], [a, x, v], [v, x, b], [a, p, x], [x, q, b]], v


def test_t_junction_vertex_has_no_false_mean_curvature():
    # The plane's exact answer is H = 0 at v. Dropping the zero-area triangle's terms (they are
    # ∞·0) left L_B = |b - a| / 2A at v: H = 1.5 reported as a value.
    V, P, v = t_junction()
    t = topo(V, P)
    assert not t.fixed_vertices[v]
    for a in AREAS:
        H, d = mean_curvature(V, t, area=a)
        assert not d[v] and H[v] == 0.0
        from addon.core.curvature import zero_area_triangles
        np.testing.assert_array_equal(zero_area_triangles(V, t, a), [0])
        K, dK = gaussian_curvature(V, t, area=a)
        assert dK[v] and abs(K[v]) < 1e-12  # flat: angle sum 2π, zero-area triangle adds π
    # Lifted off the segment (a proper, thin triangle) v keeps a value, and the plane's 0.
    V1, P1, v1 = t_junction(1e-6)
    H1, d1 = mean_curvature(V1, topo(V1, P1))
    assert d1[v1] and abs(H1[v1]) < 1e-6


@pytest.mark.parametrize("seed", range(4))
def test_t_junction_moved_and_stored_in_float32_has_no_false_mean_curvature(seed):
    # Rotated, scaled and moved, then rounded to float32 as Blender stores it: v lands off the
    # segment by the rounding (1e-8 of its coordinates), the zero-area test alone (1e-12) passed
    # it, and its cotangents of ~1e8 gave H = 4.6 at v on a flat sheet.
    from addon.core.curvature import FLOAT32_ROUNDING, rounding_height, zero_area_triangles

    V, P, v = t_junction()
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    W32 = (0.37 * V @ Q.T + rng.uniform(-5, 5, 3)).astype(np.float32)
    W = W32.astype(np.float64)  # (the operators' copy of Blender's positions: they say float32)
    t = topo(W, P)
    for H, d in (mean_curvature(W, t, rounding=FLOAT32_ROUNDING), mean_curvature(W32, t)):
        assert not d[v] and H[v] == 0.0
    np.testing.assert_array_equal(zero_area_triangles(W, t, rounding=FLOAT32_ROUNDING), [0])  # (v: the one inner vertex)
    np.testing.assert_array_equal(zero_area_triangles(W32, t), [0])
    # A thin triangle well above the rounding keeps its value (the sheet's 0).
    V1, P1, v1 = t_junction(1e3 * rounding_height(W, FLOAT32_ROUNDING) / 0.37)
    W1 = (0.37 * V1 @ Q.T + rng.uniform(-5, 5, 3)).astype(np.float32).astype(np.float64)
    H1, d1 = mean_curvature(W1, topo(W1, P1), rounding=FLOAT32_ROUNDING)
    assert d1[v1] and abs(H1[v1]) < 1e-2


@pytest.mark.parametrize("offset", [3e5, 5e6])
def test_float64_positions_far_from_the_origin_keep_their_mean_curvature(offset):
    # A unit sphere at UTM-like coordinates: its triangles (0.06 high) are far above float64's
    # rounding there, though below float32's (which decided them flat before, leaving H on none).
    from addon.core.curvature import FLOAT32_ROUNDING, principal_curvatures, zero_area_triangles

    V, F = icosphere(4)
    W = V + [offset, offset / 2, 0.0]
    t = topo(W, F)
    H, d = mean_curvature(W, t, area="voronoi")
    H0, _ = mean_curvature(V, topo(V, F), area="voronoi")
    assert d.all() and np.abs(H - H0).max() < 1e-6 and len(zero_area_triangles(W, t)) == 0
    k1, k2, dk = principal_curvatures(W, t)
    assert dk.all() and np.abs(k1 - 1).max() < 0.05 and np.abs(k2 - 1).max() < 0.05
    # Stored as float32 the same sphere is rounding (~0.03 per coordinate at 3e5): no value.
    assert not mean_curvature(W, t, rounding=FLOAT32_ROUNDING)[1].any()
    assert not mean_curvature(W.astype(np.float32), t)[1].any()


def test_rounding_follows_the_dtype_and_is_checked():
    from addon.core.curvature import FLOAT32_ROUNDING, FLOAT64_ROUNDING, positions_rounding

    V = np.zeros((3, 3))
    assert positions_rounding(V) == FLOAT64_ROUNDING == 2.0 ** -53
    assert positions_rounding(V.astype(np.float32)) == FLOAT32_ROUNDING == 2.0 ** -24
    assert positions_rounding(V.astype(np.float16)) == 2.0 ** -11
    assert positions_rounding(V.tolist()) == positions_rounding(V.astype(int)) == FLOAT64_ROUNDING
    assert positions_rounding(V, 1e-3) == 1e-3
    Vs, Fs = icosphere(1)
    for bad in (0.0, 1e-20, 0.5, -1.0, float("nan")):
        with pytest.raises(ValueError, match="relative rounding"):
            mean_curvature(Vs, topo(Vs, Fs), rounding=bad)


def test_gaussian_curvature_shares_the_mean_curvature_pass_at_the_same_rounding(monkeypatch):
    from addon.core import curvature
    from addon.core.curvature import FLOAT32_ROUNDING, gaussian_curvature

    V, F = icosphere(3)
    t = topo(V, F)
    calls = []
    real = curvature.vertex_sums
    monkeypatch.setattr(curvature, "vertex_sums", lambda *a, **k: calls.append(k["thin_rounding"]) or real(*a, **k))
    mean_curvature(V, t, rounding=FLOAT32_ROUNDING)
    gaussian_curvature(V, t, rounding=FLOAT32_ROUNDING)  # shared
    gaussian_curvature(V, t)  # K does not depend on the rounding: shared too
    mean_curvature(V, t)  # another rounding: which triangles are thin is decided again
    assert calls == [4 * FLOAT32_ROUNDING, 4 * 2.0 ** -53]


@pytest.mark.parametrize("on_plans", [False, True])
@pytest.mark.parametrize("mesh", ["bunny", "hemisphere", "fandisk"])
def test_values_do_not_depend_on_what_ran_before(request, mesh, on_plans):
    """Every curvature has the same bits on a new topology as on one that smoothing, enhancement
    and other curvature calls have used at other positions (with their gather plans and tables
    built), and asked in another order: each vertex's terms are always added in one order, with
    ``bincount`` (the numpy core's default) or on the plans (``sums_on_plans``, as in Blender)."""
    from addon.core import enhance, laplace_beltrami, smooth, uniform_laplacian

    V, P = request.getfixturevalue(mesh)

    def topology():
        t = topo(V, P)
        t.sums_on_plans = on_plans
        return t

    fresh = all_quantities(V, topology())
    used = topology()
    moved = V + 1e-3 * np.sin(7.0 * V[:, [1, 2, 0]])
    for method in ("UNIFORM", "COTAN"):
        smooth(moved, used, method, 2)
        enhance(moved, used, method, 2, 2.0)
    laplace_beltrami(moved, used), uniform_laplacian(moved, used), principal_curvatures(moved, used)
    gaussian_curvature(V, used, area="voronoi")  # first, at the positions compared
    again = all_quantities(V, used)
    assert fresh.keys() == again.keys()
    for name in fresh:
        np.testing.assert_array_equal(again[name][1], fresh[name][1], err_msg=name)
        np.testing.assert_array_equal(again[name][0], fresh[name][0], err_msg=name)


def test_a_far_loose_vertex_does_not_make_other_triangles_thin():
    # The rounding is each triangle's own: a vertex (or a part) far away, stored as coarsely as
    # its coordinates make it, says nothing about the triangles near the origin.
    from addon.core.curvature import zero_area_triangles

    V, P, v = t_junction(1e-5)  # a thin, proper triangle: 1e-5 high, far above its rounding
    for far in (None, 1e4):
        W = V if far is None else np.vstack((V, [[far, 0.0, 0.0]]))
        t = topo(W, P)
        H, d = mean_curvature(W, t)
        assert d[v] and abs(H[v]) < 1e-3 and len(zero_area_triangles(W, t)) == 0


def test_collapsed_fan_vertex_is_undefined():
    V, P, _ = CASES["collapsed fan"]
    t = topo(V, P)
    from addon.core.laplace import triangle_geometry, vertex_areas

    g = triangle_geometry(V, t.triangles)
    A = vertex_areas(len(V), t.triangles, g)
    zero = A == 0
    assert zero[0]
    for a in AREAS:
        assert not mean_curvature(V, t, a)[1][zero].any()
        assert not gaussian_curvature(V, t, a)[1][zero].any()
        # the rest is defined, but for the vertices of triangles with coincident vertices
        from addon.core.manifold import coincident_vertices
        welded = coincident_vertices(V, t)
        assert welded[zero].all() and welded.sum() < len(V) // 2
        assert mean_curvature(V, t, a)[1][~zero & ~welded].all()


@pytest.mark.parametrize(
    "fn",
    [
        uniform_mean_curvature,
        mean_curvature,
        gaussian_curvature,
        principal_curvatures,
        lambda V, t: curvature_by_kind(V, t, "MEAN", area="voronoi"),
    ],
)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_coordinates_raise_with_count(fn, bad):
    V, F = icosphere(1)
    V = V.copy()
    V[[3, 7, 11], 1] = bad
    V[7, 2] = bad  # two bad coordinates in one vertex still count once
    with pytest.raises(ValueError, match=r"\b3 vertices\b"):
        fn(V, topo(V, F))
    V[[7, 11]] = 0.0
    with pytest.raises(ValueError, match=r"\b1 vertex\b"):
        fn(V, topo(V, F))


def test_dispatch_matches_functions_and_rejects_unknown():
    V, F = icosphere(2)
    t = topo(V, F)
    np.testing.assert_array_equal(curvature_by_kind(V, t, "UNIFORM_MEAN")[0], uniform_mean_curvature(V, t)[0])
    np.testing.assert_array_equal(
        curvature_by_kind(V, t, "MEAN", area="voronoi", signed=True)[0], mean_curvature(V, t, "voronoi", True)[0]
    )
    np.testing.assert_array_equal(curvature_by_kind(V, t, "GAUSSIAN", area="voronoi")[0], gaussian_curvature(V, t, "voronoi")[0])
    with pytest.raises(ValueError, match="kind"):
        curvature_by_kind(V, t, "CURVY")
    with pytest.raises(ValueError, match="area"):
        mean_curvature(V, t, area="circumcentric")
    with pytest.raises(ValueError, match="shape"):
        mean_curvature(V[:, :2], t)


def test_float32_input_computed_in_float64():
    V, F = icosphere(2)
    t = topo(V, F)
    V32 = V.astype(np.float32)
    H32, _ = mean_curvature(V32, t)
    H64, _ = mean_curvature(V32.astype(np.float64), t)
    assert H32.dtype == np.float64
    np.testing.assert_array_equal(H32, H64)


@pytest.mark.parametrize("area", AREAS)
def test_second_kind_on_unchanged_positions_reuses_the_sums(area):
    """Mean then Gaussian curvature share one pass over the triangles, remembered with the
    topology for the positions it was made from: equal to a fresh computation, bit for bit,
    and never reused once the positions change (even in place, in the same array)."""
    V, F = torus(48, 16)
    V = V + 0.01 * np.random.default_rng(3).standard_normal(V.shape)
    t = topo(V, F)
    H, _ = mean_curvature(V, t, area=area)
    assert t.has_table(("curvature_sums", area))
    K, _ = gaussian_curvature(V, t, area=area)
    np.testing.assert_array_equal(K, gaussian_curvature(V, topo(V, F), area=area)[0])
    H_again, _ = mean_curvature(V, t, area=area)
    np.testing.assert_array_equal(H_again, H)  # the shared sums were not modified by their users

    moved = V.copy()
    mean_curvature(moved, t, area=area)
    moved[::7] *= 1.1  # in place: the remembered copy must not follow
    for fn in (gaussian_curvature, mean_curvature):
        np.testing.assert_array_equal(fn(moved, t, area=area)[0], fn(moved, topo(V, F), area=area)[0])
        assert not np.array_equal(fn(moved, t, area=area)[0], fn(V, topo(V, F), area=area)[0])
    # Signed mean curvature needs normals the unsigned pass did not sum: computed, not reused wrongly.
    Hs, _ = mean_curvature(moved, t, area=area, signed=True)
    np.testing.assert_array_equal(Hs, mean_curvature(moved, topo(V, F), area=area, signed=True)[0])


def test_positions_must_match_the_topology():
    # The kernels gather without bounds checks: a row count that does not match would read
    # other rows (wrong values marked defined) or drop some, silently.
    from addon.core import enhance, smooth
    from addon.core.implicit_smoothing import enclosed_volume, smooth_implicit, time_scale
    from addon.core.laplace import laplace_beltrami, uniform_laplacian
    from addon.core.taubin import smooth_taubin
    from addon.core.curvature import principal_curvatures, vertex_normals

    V, F = icosphere(2)
    t = topo(V, F)
    calls = [lambda X: mean_curvature(X, t), lambda X: gaussian_curvature(X, t),
             lambda X: uniform_mean_curvature(X, t), lambda X: principal_curvatures(X, t),
             lambda X: smooth(X, t, "UNIFORM"), lambda X: smooth(X, t, "COTAN"), lambda X: enhance(X, t),
             lambda X: smooth_taubin(X, t), lambda X: smooth_implicit(X, t), lambda X: laplace_beltrami(X, t),
             lambda X: uniform_laplacian(X, t), lambda X: vertex_normals(X, t), lambda X: time_scale(X, t),
             lambda X: enclosed_volume(X, t)]
    for X in (V[:-3], np.vstack((V, V[:5]))):
        for call in calls:
            with pytest.raises(ValueError, match=rf"positions have {len(X)} rows but the topology has {len(V)} vertices"):
                call(X)


def test_a_polygon_repeating_a_vertex_leaves_its_vertices_without_curvature():
    # Its zero-length edge made atan2(0, -0.0) = π: an angle sum off by π, K = -103 at a sphere
    # vertex, marked defined.
    V, F = icosphere(2)
    a, b, c = F[0]
    polygons = [list(f) for f in F[1:]] + [[a, b, b, c]]  # the same surface, one corner repeated
    t = MeshTopology.from_polygons(len(V), polygons)
    reference, _ = gaussian_curvature(V, topo(V, F))
    for values, defined in (gaussian_curvature(V, t), mean_curvature(V, t)):
        assert not defined[[a, b]].any()
        assert defined.sum() >= len(V) - 3
    K, defined = gaussian_curvature(V, t)
    np.testing.assert_allclose(K[defined], reference[defined], rtol=1e-12)


@pytest.mark.parametrize("scale", [1e80, 1e-90])
def test_scales_beyond_float64s_reach_are_refused(scale):
    # Areas square the cross products (length⁴): at 1e80 H was undefined everywhere and K = 0
    # "defined"; at 1e-90 everything undefined, silently. 1e±60 still computes exactly.
    V, F = icosphere(2)
    t = topo(V, F)
    with pytest.raises(ValueError, match="rescale the mesh first"):
        mean_curvature(V * scale, t)
    for ok in (1e60, 1e-60):
        H, defined = mean_curvature(V * ok, t)
        assert defined.all()
        np.testing.assert_allclose(H * ok, mean_curvature(V, t)[0], rtol=1e-9)


def test_shape_index_of_a_swapped_pair_is_the_same_shape():
    from addon.core.curvature import shape_index

    assert shape_index(1.0, 0.0) == pytest.approx(0.5)  # a ridge
    assert shape_index(0.0, 1.0) == pytest.approx(0.5)  # not a cap
    assert shape_index(-1.0, 0.0) == pytest.approx(-0.5)


@pytest.mark.parametrize("offset", [(0, 0, 0), (100, 50, 0)])
def test_shape_index_of_a_plane_in_float32_is_flat_not_noise(offset):
    """A tilted plane rounded to float32 (as Blender stores it) has rounding noise for curvature,
    whose k1 : k2 ratio picked shapes from cups to caps; below flat_curvedness it is 0. Far from
    the origin the rounding, and the noise, are larger."""
    from addon.core.curvature import FLOAT32_ROUNDING, curvedness, flat_curvedness, principal_curvatures, shape_index

    V, F = grid_plane(20, 20, jitter=0.2, seed=3)
    a, b = 0.7, 0.4  # tilted about two axes, then stored as float32
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    V = (V @ (Rx @ Ry).T + offset).astype(np.float32).astype(np.float64)
    t = topo(V, F)
    k1, k2, defined = principal_curvatures(V, t, rounding=FLOAT32_ROUNDING)
    C = curvedness(k1, k2, defined)
    floor = flat_curvedness(V, t, rounding=FLOAT32_ROUNDING)
    assert C.max() > 0 and (C < floor).all()  # noise, all of it below the floor
    np.testing.assert_array_equal(flat_curvedness(V.astype(np.float32), t), floor)  # (the dtype says it)
    assert np.abs(shape_index(k1, k2, defined)).max() > 0.5  # which alone picks shapes
    np.testing.assert_array_equal(shape_index(k1, k2, defined, flat_below=floor), 0.0)


@pytest.mark.parametrize("mesh", ["sphere", "torus"])
def test_the_flat_floor_leaves_curved_meshes_alone(mesh):
    from addon.core.curvature import flat_curvedness, principal_curvatures, shape_index

    V, F = icosphere(4) if mesh == "sphere" else torus(96, 32)
    t = topo(V, F)
    k1, k2, defined = principal_curvatures(V, t)
    np.testing.assert_array_equal(shape_index(k1, k2, defined, flat_below=flat_curvedness(V, t)),
                                  shape_index(k1, k2, defined))


def test_the_flat_floor_leaves_a_dense_bowl_alone():
    # A floor growing with the density (1e-6 L / h^2 before) rose above real curvature: this bowl's
    # curvedness 0.5 against 0.52, and every vertex got S = 0 (now 0.04-0.05).
    from addon.core.curvature import flat_curvedness, principal_curvatures, shape_index

    V, F = grid_plane(700, 700)
    V = V / np.ptp(V[:, 0]) - [0.5, 0.5, 0.0]
    R = 2.0
    V[:, 2] = R - np.sqrt(R * R - V[:, 0] ** 2 - V[:, 1] ** 2)  # a bowl resting on the origin
    V = V.astype(np.float32).astype(np.float64)
    t = topo(V, F)
    k1, k2, defined = principal_curvatures(V, t)
    floor = flat_curvedness(V, t)
    assert floor[defined].max() < 0.2 * 0.5
    S = shape_index(k1, k2, defined, flat_below=floor)
    assert (S[defined] < -0.9).mean() > 0.99  # a cup (normals up, into the bowl), not flat


def test_wound_inward_tells_a_closed_surface_whose_normals_point_in():
    from addon.core.curvature import wound_inward
    from addon.core.implicit_smoothing import enclosed_volume

    V, F = icosphere(3)
    F = np.asarray(F)
    for offset in (0.0, 1e4):  # (the sum is taken about the mean position: no cancellation far away)
        W = V + offset
        out, inside = topo(W, F), topo(W, F[:, ::-1])
        assert not wound_inward(W, out) and wound_inward(W, inside)
        assert enclosed_volume(W, inside) < 0 < enclosed_volume(W, out)  # the same sign as the direct sum
    # Open: no inside, whichever way it is wound.
    keep = V[F].mean(axis=1)[:, 2] < 0.5
    assert not wound_inward(V, topo(V, F[keep][:, ::-1]))
    # Two closed parts: judged by their total volume (documented), here the big outward one.
    small = 0.3 * V + 3.0
    both = np.vstack((V, small))
    parts = np.vstack((F, F[:, ::-1] + len(V)))
    assert not wound_inward(both, topo(both, parts))



def test_flat_curvedness_of_edges_far_below_the_rounding_is_huge_without_warnings():
    """``r / h²`` with ``h²`` underflowing to 0 (edges below 1e-154) divided by zero: now
    ``(r / h) / h``, which is as large as float64 goes there, and says so silently: such a
    vertex is flat to any curvature."""
    import warnings

    from addon.core.curvature import flat_curvedness

    V, F = icosphere(2)
    speck = np.array([[0.0, 0.0, 0.0], [1e-158, 0.0, 0.0], [0.0, 1e-158, 0.0]])  # edges of 1e-158
    t = MeshTopology.from_triangles(len(V) + 3, np.vstack([F, [[len(V), len(V) + 1, len(V) + 2]]]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        floor = flat_curvedness(np.vstack([V, speck]), t)
    assert (floor[len(V):] > 1e300).all()
    alone = flat_curvedness(V, MeshTopology.from_triangles(len(V), F))
    np.testing.assert_array_equal(floor[:len(V)], alone)  # (the speck changes no other vertex's)


def test_every_public_curvature_function_says_when_it_got_triangles_instead_of_a_topology():
    from addon.core import curvature

    V, F = icosphere(1)
    for name in ("uniform_mean_curvature", "mean_curvature", "gaussian_curvature", "principal_curvatures",
                 "zero_area_triangles", "flat_curvedness", "wound_inward", "part_volumes", "vertex_normals"):
        with pytest.raises(TypeError, match=r"topology must be a MeshTopology, e.g. MeshTopology.from_triangles"):
            getattr(curvature, name)(V, np.asarray(F))

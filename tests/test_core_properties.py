"""Property-based tests (hypothesis) of the numerical core on random small meshes.

Meshes: a few small bases (closed sphere, open grid, quad/n-gon mesh, torus)
with random noise, then random degenerate perturbations (coincident and
collinear vertices, collapsed fans, duplicated faces → non-manifold edges,
unreferenced vertices, flipped faces, huge/tiny scale).

Invariants: finite output everywhere with a consistent mask, fixed vertices
never move, α = 1 is the identity, curvature is invariant under translation
and rotation and scales as H ∝ 1/s, K ∝ 1/s², H_U ∝ s.
"""

import os

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from addon.core import (  # noqa: E402
    MeshTopology,
    count_flipped_triangles,
    enhance,
    gaussian_curvature,
    mean_curvature,
    principal_curvatures,
    smooth,
    uniform_mean_curvature,
)
from addon.core.primitives import grid_plane, icosphere, torus  # noqa: E402

#: Modest by default to keep the suite fast; set LAPIS_HYPOTHESIS_EXAMPLES=2000 for a deep run.
SETTINGS = dict(
    deadline=None,
    max_examples=int(os.environ.get("LAPIS_HYPOTHESIS_EXAMPLES", "40")),
    suppress_health_check=[HealthCheck.too_slow],
)
AREAS = ("barycentric", "voronoi")


def _quad_ngon_mesh():
    """A closed box of quads with one face split into a pentagon + triangle (n-gons, mixed sizes)."""
    V = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1], [0.5, 0, 1]],
        dtype=float,
    )
    P = [[0, 3, 2, 1], [4, 8, 5, 6, 7], [0, 1, 5, 8, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return V, P


def _bases():
    s = icosphere(1)
    g = grid_plane(5, 4)
    q = _quad_ngon_mesh()
    tor = torus(8, 5)
    return {
        "sphere": (s[0], [list(f) for f in s[1]]),
        "grid": (g[0], [list(f) for f in g[1]]),
        "box": q,
        "torus": (tor[0], [list(f) for f in tor[1]]),
    }


BASES = _bases()


@st.composite
def meshes(draw, degenerate=True):
    name = draw(st.sampled_from(sorted(BASES)))
    V, P = BASES[name]
    V = V.copy()
    P = [list(p) for p in P]
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    noise = draw(st.sampled_from([0.0, 0.01, 0.05]))
    V += noise * rng.standard_normal(V.shape)
    if degenerate:
        ops = draw(
            st.lists(
                st.sampled_from(["coincident", "collinear", "collapse_fan", "dup_face", "unreferenced",
                                 "flip_face", "zero_face", "sliver"]),
                max_size=3,
            )
        )
        n = len(V)
        for op in ops:
            i, j, k = (int(x) for x in rng.integers(0, n, 3))
            f = int(rng.integers(0, len(P)))
            if op == "coincident":
                V[i] = V[j]
            elif op == "collinear":
                V[i] = V[j] + rng.uniform(-2, 2) * (V[k] - V[j])
            elif op == "collapse_fan":
                for p in P:
                    if i in p:
                        V[p] = V[i]
            elif op == "dup_face":
                P.append(list(P[f]))
            elif op == "unreferenced":
                V = np.vstack((V, rng.standard_normal((2, 3))))
            elif op == "flip_face":
                P[f] = P[f][::-1]
            elif op == "zero_face" and len({i, j, k}) == 3:
                P.append([i, j, k])
                V[k] = 0.5 * (V[i] + V[j])
            elif op == "sliver":
                p = P[f]
                V[p[0]] = V[p[1]] + 1e-9 * (V[p[2]] - V[p[1]]) + 1e-13
    return V, P


def outputs(V, t):
    out = {"H_U": uniform_mean_curvature(V, t)}
    for a in AREAS:
        out["H_" + a] = mean_curvature(V, t, area=a)
        out["Hs_" + a] = mean_curvature(V, t, area=a, signed=True)
        out["K_" + a] = gaussian_curvature(V, t, area=a)
    k1, k2, d = principal_curvatures(V, t)
    out["k1"], out["k2"] = (k1, d), (k2, d)
    return out


@settings(**SETTINGS)
@given(meshes(), st.sampled_from(["UNIFORM", "COTAN"]), st.integers(1, 30), st.sampled_from([1.0, 2.0, 50.0]))
def test_finite_output_and_fixed_vertices(mesh, method, iterations, alpha):
    V, P = mesh
    t = MeshTopology.from_polygons(len(V), P)
    for name, (val, d) in outputs(V, t).items():
        assert np.isfinite(val).all(), name
        assert np.all(val[~d] == 0.0), name
        assert not d[t.fixed_vertices].any(), name
    X = smooth(V, t, method, iterations=iterations)
    assert np.isfinite(X).all()
    fixed = t.fixed_vertices
    np.testing.assert_array_equal(X[fixed], V[fixed])
    try:
        E = enhance(V, t, method, iterations=iterations, alpha=alpha)
    except ValueError as exc:  # allowed only as an explicit overflow refusal
        assert "too large" in str(exc)
    else:
        assert np.isfinite(E).all()
        np.testing.assert_array_equal(E[fixed], V[fixed])
        assert 0 <= count_flipped_triangles(V, E, t) <= t.n_triangles
    # curvature of the smoothed mesh is finite too
    for name, (val, _) in outputs(X, t).items():
        assert np.isfinite(val).all(), name


@settings(**SETTINGS)
@given(meshes(), st.sampled_from(["UNIFORM", "COTAN"]), st.integers(0, 15))
def test_alpha_one_is_identity(mesh, method, iterations):
    V, P = mesh
    t = MeshTopology.from_polygons(len(V), P)
    np.testing.assert_array_equal(enhance(V, t, method, iterations=iterations, alpha=1.0), V)


@settings(**SETTINGS)
@given(meshes(), st.floats(0.0, 1.0), st.sampled_from(["UNIFORM", "COTAN"]))
def test_weights_scale_the_first_step(mesh, w, method):
    V, P = mesh
    t = MeshTopology.from_polygons(len(V), P)
    full = smooth(V, t, method, iterations=1)
    part = smooth(V, t, method, iterations=1, weights=np.full(len(V), w))
    np.testing.assert_allclose(part - V, w * (full - V), rtol=1e-9, atol=1e-12 * (1 + np.abs(V).max()))


def random_rotation(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array(
        [
            [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
            [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
            [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
        ]
    )


def _unit_power(name):
    """Exponent p with value ∝ size^(−p): H_U ∝ s (p = −1), H and k ∝ 1/s, K ∝ 1/s²."""
    return -1 if name == "H_U" else 2 if name.startswith("K") else 1


def _sign_free(out):
    """Drop the sign of H where it is ambiguous (L_B ⟂ n up to rounding, e.g. next to a
    collinear n-gon fan): |H|, and k1 − k2, |k1 + k2| instead of k1, k2."""
    res = {}
    for name, (val, d) in out.items():
        if name.startswith("Hs"):
            res[name] = (np.abs(val), d)
        elif name == "k1":
            res["k1-k2"] = (val - out["k2"][0], d)
            res["|k1+k2|"] = (np.abs(val + out["k2"][0]), d)
        elif name != "k2":
            res[name] = (val, d)
    return res


def assert_close_curvatures(A, B, V, t, tol, s=1.0):
    """``A`` (of the mesh scaled by ``s``) equals ``B`` up to units and ``tol``.

    Errors are measured against ``max |value|`` plus the natural unit of the
    quantity (mean edge length ℓ to the power −p), so exact zeros (a flat
    region) compare with rounding-level noise.
    """
    A, B = _sign_free(A), _sign_free(B)
    e = t.edges
    ell = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1).mean() if len(e) else 1.0
    for name, (val, d) in A.items():
        ref, dref = B[name]
        np.testing.assert_array_equal(d, dref, err_msg=name)
        p = _unit_power(name.lstrip("|").replace("k1-k2", "k1").replace("k1+k2|", "k1"))
        v = val * s**p
        m = np.abs(ref).max(initial=0.0) + ell ** (-p)
        assert np.all(np.abs(v - ref) <= tol * m), (name, np.abs(v - ref).max() / m)


@settings(**SETTINGS)
@given(meshes(degenerate=False), st.integers(0, 2**32 - 1), st.floats(-100, 100))
def test_translation_and_rotation_invariance(mesh, seed, shift):
    V, P = mesh
    t = MeshTopology.from_polygons(len(V), P)
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    base = outputs(V, t)
    moved = outputs(V @ R.T + shift * rng.standard_normal(3), t)
    assert_close_curvatures(moved, base, V, t, tol=1e-7)
    # smoothing is equivariant: smooth(R V + c) = R smooth(V) + c
    c = shift * rng.standard_normal(3)
    for method in ("UNIFORM", "COTAN"):
        lhs = smooth(V @ R.T + c, t, method, iterations=3)
        rhs = smooth(V, t, method, iterations=3) @ R.T + c
        np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-9 * (1 + abs(shift)))


@settings(**SETTINGS)
@given(meshes(degenerate=False), st.integers(-23, 23))
def test_scaling_powers_of_two_is_exact(mesh, k):
    """Scaling by 2^k is exact in floating point, so the results scale bit-for-bit."""
    V, P = mesh
    t = MeshTopology.from_polygons(len(V), P)
    s = 2.0**k
    base = outputs(V, t)
    scaled = outputs(V * s, t)
    for name, (val, d) in scaled.items():
        p = _unit_power(name)
        ref, dref = base[name]
        np.testing.assert_array_equal(d, dref)
        np.testing.assert_array_equal(val * s**p, ref, err_msg=name)
    np.testing.assert_array_equal(smooth(V * s, t, "COTAN", 2), smooth(V, t, "COTAN", 2) * s)


@settings(**SETTINGS)
@given(meshes(degenerate=False), st.sampled_from([1e-7, 3e-5, 1e7, 7.5e3]))
def test_scaling_extreme_sizes(mesh, s):
    V, P = mesh
    t = MeshTopology.from_polygons(len(V), P)
    assert_close_curvatures(outputs(V * s, t), outputs(V, t), V, t, tol=1e-9, s=s)


@settings(**SETTINGS)
@given(meshes(), st.integers(1, 3))
def test_nonfinite_coordinates_always_refused(mesh, count):
    V, P = mesh
    t = MeshTopology.from_polygons(len(V), P)
    V = V.copy()
    V[:count, count % 3] = [np.nan, np.inf, -np.inf][count - 1]
    word = "vertex" if count == 1 else "vertices"
    for fn in (
        lambda: uniform_mean_curvature(V, t),
        lambda: mean_curvature(V, t),
        lambda: gaussian_curvature(V, t, "voronoi"),
        lambda: smooth(V, t, "COTAN", 1),
        lambda: enhance(V, t, "UNIFORM", 1),
    ):
        with pytest.raises(ValueError, match=rf"\b{count} {word}\b"):
            fn()

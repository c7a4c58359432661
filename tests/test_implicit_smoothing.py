"""Implicit (backward Euler) Laplace–Beltrami smoothing, enclosed volume.

The reference solve assembles ``(M − t L)`` with scipy.sparse from the
independent edge-length formulation of ``tests/reference.py`` and solves
the Dirichlet-constrained system directly (``spsolve``), for the positions
themselves rather than for the displacement as the core does.
"""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from addon.core import MeshTopology, count_flipped_triangles, smooth_cotan
from addon.core.implicit_smoothing import (
    enclosed_volume,
    is_closed_oriented,
    smooth_implicit,
    time_scale,
)
from addon.core.primitives import grid_plane, icosphere, torus
from conftest import data_path
from reference import Reference, read_obj


def topo(V, F):
    return MeshTopology.from_polygons(len(V), F)


@pytest.fixture(scope="module")
def noisy_sphere():
    V, F = icosphere(3)
    rng = np.random.default_rng(3)
    V = V * (1.0 + 0.02 * rng.standard_normal(len(V)))[:, None]
    return V, F, topo(V, F)


def mean_edge_length(V, polygons):
    pairs = set()
    for p in polygons:
        for a, b in zip(p, list(p[1:]) + [p[0]]):
            pairs.add((min(a, b), max(a, b)))
    e = np.array(sorted(pairs))
    return np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1).mean()


def reference_step(V, polygons, t, pinned=None):
    """One backward-Euler step by a direct sparse solve, Dirichlet on fixed/pinned vertices."""
    ref = Reference(V, polygons)
    C = ref.cotan_matrix(V)  # C_ij = cot α + cot β
    L = 0.5 * (C - sp.diags(np.asarray(C.sum(axis=1)).ravel()))
    M = sp.diags(ref.mass(V))
    A = (M - t * L).tocsr()
    fixed = ref.fixed.copy()
    if pinned is not None:
        fixed |= pinned
    U = np.flatnonzero(~fixed)
    Fx = np.flatnonzero(fixed)
    rhs = (M @ V)[U] - A[U][:, Fx] @ V[Fx]
    X = V.copy()
    X[U] = spla.spsolve(A[U][:, U].tocsc(), rhs)
    return X


def test_matches_direct_sparse_solve_closed(noisy_sphere):
    V, F, t = noisy_sphere
    X, info = smooth_implicit(V, t, iterations=1, time_step=2.0)
    h = mean_edge_length(V, F)
    assert info.time == pytest.approx(2.0 * h * h, rel=1e-12)
    R = reference_step(V, F, info.time)
    assert np.abs(X - R).max() < 1e-8 * np.abs(V).max()
    assert info.converged and info.residuals[0] < 1e-9
    assert np.abs(X - V).max() > 1e-3  # it did smooth


def test_matches_direct_sparse_solve_open_with_pins(hemisphere):
    V, P = hemisphere
    t = topo(V, P)
    rng = np.random.default_rng(0)
    V = V + 0.002 * rng.standard_normal(V.shape) * ~t.boundary_vertices[:, None]
    pinned = rng.random(len(V)) < 0.1
    w = np.where(pinned, 0.0, 1.0)
    X, info = smooth_implicit(V, t, time_step=5.0, weights=w)
    R = reference_step(V, P, info.time, pinned)
    assert np.abs(X - R).max() < 1e-8 * np.abs(V).max()
    np.testing.assert_array_equal(X[pinned], V[pinned])
    b = t.boundary_vertices
    np.testing.assert_array_equal(X[b], V[b])


def test_matches_direct_solve_over_iterations_area_unit():
    V, P = read_obj(data_path("bunny_3485.obj"))
    t = topo(V, P)
    X, info = smooth_implicit(V, t, iterations=2, time_step=1e-4, time_unit="AREA")
    area = time_scale(V, t, "AREA")[0]
    assert info.time == pytest.approx(1e-4 * area, rel=1e-12)
    R = reference_step(reference_step(V, P, info.time), P, info.time)  # L, M rebuilt each step
    assert np.abs(X - R).max() < 1e-8 * np.abs(V).max()
    assert len(info.cg_iterations) == 2 and info.converged


@pytest.mark.parametrize("unit", ["EDGE", "AREA"])
@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_scale_invariant(noisy_sphere, unit, scale):
    V, F, t = noisy_sphere
    ts = 2.0 if unit == "EDGE" else 2e-3
    X, _ = smooth_implicit(V, t, iterations=2, time_step=ts, time_unit=unit)
    Xs, _ = smooth_implicit(V * scale, t, iterations=2, time_step=ts, time_unit=unit)
    assert np.abs(Xs / scale - X).max() < 1e-10
    Xv, _ = smooth_implicit(V * scale, t, iterations=2, time_step=ts, time_unit=unit,
                            preserve_volume=True)
    Xv1, _ = smooth_implicit(V, t, iterations=2, time_step=ts, time_unit=unit, preserve_volume=True)
    assert np.abs(Xv / scale - Xv1).max() < 1e-10


def test_large_time_steps_stay_stable(noisy_sphere):
    V, F, t = noisy_sphere
    # explicit smoothing with a comparably large step blows up (or folds the mesh)
    with np.errstate(all="ignore"):
        try:
            E = smooth_cotan(V, t, iterations=10, step=20.0)
            exploded = count_flipped_triangles(V, E, t) > 0 or np.abs(E).max() > 1e3
        except ValueError:
            exploded = True
    assert exploded
    for ts in (1e2, 1e4, 1e6):
        X, info = smooth_implicit(V, t, iterations=1, time_step=ts)
        assert np.isfinite(X).all()
        assert count_flipped_triangles(V, X, t) == 0
        assert info.converged
    # several large steps shrink the closed surface towards its centroid, still finite and unfolded
    X, info = smooth_implicit(V, t, iterations=3, time_step=1e2)
    assert np.isfinite(X).all() and count_flipped_triangles(V, X, t) == 0
    assert np.linalg.norm(X - X.mean(axis=0), axis=1).max() < 0.1
    # with volume preservation a huge step gives a rounder sphere of the input's volume
    X, info = smooth_implicit(V, t, iterations=1, time_step=1e4, preserve_volume=True)
    r = np.linalg.norm(X - X.mean(axis=0), axis=1)
    assert r.std() / r.mean() < np.linalg.norm(V, axis=1).std() / 3
    assert abs(r.mean() - 1.0) < 0.01
    assert info.volume_preserved and count_flipped_triangles(V, X, t) == 0


def test_volume_preserved_exactly_closed_mesh():
    V, F = torus(48, 24)
    rng = np.random.default_rng(5)
    V = V + 0.01 * rng.standard_normal(V.shape)
    t = topo(V, F)
    assert is_closed_oriented(t)
    v0 = enclosed_volume(V, t)
    X, info = smooth_implicit(V, t, iterations=2, time_step=1.0)
    assert enclosed_volume(X, t) < v0 * 0.995  # it shrinks without preservation
    X, info = smooth_implicit(V, t, iterations=2, time_step=1.0, preserve_volume=True)
    assert info.volume_preserved and info.message == ""
    assert abs(enclosed_volume(X, t) / v0 - 1.0) < 1e-9
    assert info.volume_before == v0 and abs(info.volume_after / v0 - 1.0) < 1e-9
    # with pinned vertices (which stay put) and fractional weights
    w = rng.random(len(V))
    w[::7] = 0.0
    X, info = smooth_implicit(V, t, iterations=2, time_step=1.0, weights=w, preserve_volume=True)
    assert info.volume_preserved
    assert abs(enclosed_volume(X, t) / v0 - 1.0) < 1e-9
    np.testing.assert_array_equal(X[::7], V[::7])


def test_separate_parts_are_smoothed_as_if_alone():
    """One time unit and one volume rescale for the whole mesh pushed two spheres apart
    (centers ±3 → ±16.7) and let a larger part change a smaller one's result."""
    from addon.core.implicit_smoothing import part_time_scales

    V, F = icosphere(2)
    V = V * (1 + 0.05 * np.random.default_rng(0).standard_normal((len(V), 1)))
    n = len(V)
    big = 10.0 * V + [1000.0, 0.0, 0.0]
    both = np.vstack([V - [3.0, 0.0, 0.0], big])
    t_both = topo(both, np.vstack([F, F + n]))
    factors, lengths = part_time_scales(both, t_both)
    assert len(factors) == 2 and lengths[1] == pytest.approx(10.0 * lengths[0])
    for preserve in (False, True):
        X, info = smooth_implicit(both, t_both, iterations=2, preserve_volume=preserve)
        alone, _ = smooth_implicit(V - [3.0, 0.0, 0.0], topo(V, F), iterations=2, preserve_volume=preserve)
        big_alone, _ = smooth_implicit(big, topo(V, F), iterations=2, preserve_volume=preserve)
        np.testing.assert_allclose(X[:n], alone, rtol=0, atol=1e-9)
        np.testing.assert_allclose(X[n:], big_alone, rtol=0, atol=1e-9 * 1000)
        if preserve:
            assert info.volume_preserved
            np.testing.assert_allclose(X[:n].mean(axis=0), (V - [3.0, 0, 0]).mean(axis=0), atol=0.02)


@pytest.mark.parametrize("case", ["torus_preserving_volume", "unconverged_solve"])
def test_a_step_that_spreads_the_mesh_out_is_refused(case, monkeypatch):
    """Volume preservation by rescaling inflated a torus whose tube thinned (10 steps of 1.0: 18x
    its size), and an unconverged solve (a time step of 1e6 on a mesh at 1e34) came out 122x
    larger: smoothing draws a mesh together, so a step that spreads it out more than twice is
    refused, not returned."""
    from addon.core import implicit_smoothing

    if case == "torus_preserving_volume":
        V, F = torus(48, 24)
        V = V + 0.01 * np.random.default_rng(5).standard_normal(V.shape)
        kwargs = dict(iterations=10, time_step=1.0, preserve_volume=True)
    else:  # (which steps a real unconverged solve spreads out depends on the rounding: a stand-in)
        V, F = icosphere(2)
        solve = implicit_smoothing._cg

        def spreading_solve(system, B, tol, max_iterations):
            D, its, residual, _ = solve(system, B, tol, 3)
            return D * -400.0, its, residual, False

        monkeypatch.setattr(implicit_smoothing, "_cg", spreading_solve)
        kwargs = dict(iterations=3, time_step=1.0)
    with pytest.raises(ValueError, match="implicit smoothing went unstable at this time step: after solver step "
                                         r"\d+ the mesh spread out .* times .*use a smaller Time Step"):
        smooth_implicit(V, topo(V, F), **kwargs)


def test_enclosed_volume_sphere_and_translation():
    V, F = icosphere(4, radius=2.0)
    t = topo(V, F)
    v = enclosed_volume(V, t)
    assert v == pytest.approx(4.0 / 3.0 * np.pi * 8.0, rel=5e-3)
    assert enclosed_volume(V + [10.0, -3.0, 7.0], t) == pytest.approx(v, rel=1e-12)
    assert enclosed_volume(V, topo(V, F[:, ::-1])) == pytest.approx(-v, rel=1e-14)


def test_volume_on_open_mesh_is_skipped_and_reported(hemisphere):
    V, P = hemisphere
    t = topo(V, P)
    assert not is_closed_oriented(t)
    X0, _ = smooth_implicit(V, t, time_step=3.0)
    X, info = smooth_implicit(V, t, time_step=3.0, preserve_volume=True)
    assert not info.volume_preserved and "not closed" in info.message
    np.testing.assert_array_equal(X, X0)


def test_inconsistent_winding_is_not_closed():
    V, F = icosphere(1)
    F = F.copy()
    F[0] = F[0, ::-1]
    t = topo(V, F)
    assert not t.boundary_vertices.any() and not is_closed_oriented(t)


def test_plane_stays_plane():
    V, F = grid_plane(20, 15, jitter=0.24, seed=2)
    t = topo(V, F)
    X, info = smooth_implicit(V, t, iterations=2, time_step=50.0)
    np.testing.assert_array_equal(X[:, 2], 0.0)
    # the cotan Laplacian of a flat mesh is zero: with the boundary fixed nothing moves
    assert np.abs(X - V).max() < 1e-12
    # a tilted plane stays in its plane
    rot = np.linalg.qr(np.random.default_rng(1).standard_normal((3, 3)))[0]
    Vr = V @ rot.T + [0.3, -2.0, 1.0]
    Xr, _ = smooth_implicit(Vr, t, iterations=2, time_step=50.0)
    normal = rot[:, 2]
    assert np.abs((Xr - Vr) @ normal).max() < 1e-12
    b = t.boundary_vertices
    np.testing.assert_array_equal(Xr[b], Vr[b])


def test_boundary_fixed_bit_exact(hemisphere):
    V, P = hemisphere
    t = topo(V, P)
    b = t.boundary_vertices
    X, _ = smooth_implicit(V, t, iterations=3, time_step=10.0)
    np.testing.assert_array_equal(X[b], V[b])
    assert np.abs(X[~b] - V[~b]).max() > 1e-4


def test_nonmanifold_and_unused_fixed():
    V, F = icosphere(2)
    F = np.vstack((F, F[:1]))
    V = np.vstack((V, [[3.0, 3.0, 3.0]]))
    t = topo(V, F)
    X, _ = smooth_implicit(V, t, iterations=2, time_step=5.0)
    fixed = t.fixed_vertices
    np.testing.assert_array_equal(X[fixed], V[fixed])
    assert np.isfinite(X).all()


def test_weights_zero_pin_and_fractional_blend(noisy_sphere):
    V, F, t = noisy_sphere
    w = np.ones(len(V))
    w[:50] = 0.0
    X1, _ = smooth_implicit(V, t, time_step=3.0, weights=w)
    np.testing.assert_array_equal(X1[:50], V[:50])
    w_half = w * 0.5
    Xh, _ = smooth_implicit(V, t, time_step=3.0, weights=w_half)
    np.testing.assert_allclose(Xh, V + 0.5 * (X1 - V), rtol=0, atol=1e-14)
    # all pinned: nothing moves
    X0, info = smooth_implicit(V, t, time_step=3.0, weights=np.zeros(len(V)))
    np.testing.assert_array_equal(X0, V)


def test_identity_cases_and_input_untouched(noisy_sphere):
    V, F, t = noisy_sphere
    V0 = V.copy()
    for kwargs in ({"iterations": 0}, {"time_step": 0.0}):
        X, info = smooth_implicit(V, t, **kwargs)
        np.testing.assert_array_equal(X, V)
        assert X is not V
    smooth_implicit(V, t, iterations=2, preserve_volume=True)
    np.testing.assert_array_equal(V, V0)


def test_convergence_info_and_iteration_bound(noisy_sphere):
    V, F, t = noisy_sphere
    X, info = smooth_implicit(V, t, iterations=2)
    assert info.converged and len(info.cg_iterations) == 2 and max(info.cg_iterations) < 2000
    assert max(info.residuals) < 1e-9 and info.free_vertices == len(V)
    X, info = smooth_implicit(V, t, iterations=1, cg_max_iterations=2)
    assert not info.converged and info.cg_iterations == [2] and np.isfinite(X).all()


def test_polygons_use_the_triangulation():
    # a bumpy quad grid: quads are split 0-2 as in Blender; same result as the explicit split
    V, _ = grid_plane(12, 10)
    V[:, 2] = 0.1 * np.sin(7 * V[:, 0]) * np.cos(5 * V[:, 1])
    nx, ny = 12, 10
    quads = [[i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1]
             for i in range(nx - 1) for j in range(ny - 1)]
    tris = [q for a, b, c, d in quads for q in ([a, b, c], [a, c, d])]
    Xq, _ = smooth_implicit(V, topo(V, quads), time_step=1e-3, time_unit="AREA")
    Xt, _ = smooth_implicit(V, topo(V, tris), time_step=1e-3, time_unit="AREA")
    np.testing.assert_allclose(Xq, Xt, rtol=0, atol=1e-13)
    # the edge unit counts the polygons' own edges (no diagonals)
    h = time_scale(V, topo(V, quads))[1]
    assert h == pytest.approx(mean_edge_length(V, quads), rel=1e-12)


def test_progress_called(noisy_sphere):
    V, F, t = noisy_sphere
    calls = []
    smooth_implicit(V, t, iterations=2, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(1, 2), (2, 2)]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"iterations": -1},
        {"time_step": -1.0},
        {"time_step": float("nan")},
        {"time_step": float("inf")},
        {"time_unit": "BBOX"},
        {"tolerance": 0.0},
        {"cg_max_iterations": 0},
    ],
)
def test_invalid_parameters_raise(noisy_sphere, kwargs):
    V, F, t = noisy_sphere
    with pytest.raises(ValueError):
        smooth_implicit(V, t, **kwargs)


def test_non_finite_input_raises(noisy_sphere):
    V, F, t = noisy_sphere
    V = V.copy()
    V[3, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        smooth_implicit(V, t)


def test_a_solve_stopped_by_the_iteration_cap_keeps_its_best_iterate():
    # bunny_3485's slivers make the last steps' systems badly conditioned: CG stops at its cap,
    # and its last iterate had 0.79 of the right-hand side's residual (the best one 0.008).
    from conftest import data_path
    from reference import read_obj

    V, P = read_obj(data_path("bunny_3485.obj"))
    t = MeshTopology.from_polygons(len(V), P)
    X, info = smooth_implicit(V, t, iterations=5, time_step=10.0)
    assert not info.converged and info.cg_iterations[-1] == 2000
    assert info.residuals[-1] < 0.05
    assert np.isfinite(X).all()


def test_the_solver_structure_is_kept_with_the_topology_and_counted():
    """Kept in the topology's tables, the memory budget of the kept connectivity counts it and
    dropping the topology drops it (it was in a module-level table, 16.9 MB uncounted at 80k)."""
    V, F = icosphere(3)
    topology = MeshTopology.from_triangles(len(V), F)
    before = topology.held_bytes()
    smooth_implicit(V, topology, time_step=1.0, iterations=1)
    assert topology.has_table("lapis_implicit_structure")
    assert topology.held_bytes() > before


@pytest.mark.parametrize("scale", [1e-59, 1e-55, 1e-52, 1e52, 1e55, 1e59])
def test_scale_invariant_to_the_ends_of_the_accepted_range(noisy_sphere, scale):
    """The CG's squared norms are length⁶: beyond about 1e51 they overflowed (one iteration,
    "converged" with an error of 0.12 on a move of 0.19), below 1e-54 they underflowed (nothing
    moved, converged); the volume check's product of two volumes too. Each right-hand side is
    now solved scaled by a power of two, which scales every iterate exactly."""
    V, F, t = noisy_sphere
    X, info = smooth_implicit(V, t, iterations=2)
    Xs, info_s = smooth_implicit(V * scale, t, iterations=2)
    assert np.abs(X - V).max() > 0.1
    assert np.abs(Xs / scale - X).max() < 1e-13
    assert info_s.converged and info_s.cg_iterations == info.cg_iterations
    np.testing.assert_allclose(info_s.residuals, info.residuals, rtol=1e-3)
    Xv, info_v = smooth_implicit(V * scale, t, iterations=2, preserve_volume=True)
    assert info_v.volume_preserved, info_v.message
    np.testing.assert_allclose(Xv / scale, smooth_implicit(V, t, iterations=2, preserve_volume=True)[0],
                               rtol=0, atol=1e-13)


def test_a_residual_that_is_not_a_number_is_not_converged():
    # Python's max(0.0, nan) is 0.0: a NaN residual was reported as 0 and the solve as converged
    # (a NaN in p·q had stopped the column as if at the exact solution).
    from addon.core.implicit_smoothing import _cg

    class Diagonal:  # the solver's interface: A = diag(d)
        def __init__(self, d):
            self.d, self.inv_diag = d, 1.0 / d

        def apply(self, y, out):
            return np.multiply(self.d, y, out=out)

    d = np.linspace(1.0, 2.0, 50)
    B = np.vstack([np.sin(np.arange(50.0)), np.cos(np.arange(50.0)), np.ones(50)])
    D, _, residual, converged = _cg(Diagonal(d), B, 1e-10, 100)
    assert converged and residual < 1e-10
    np.testing.assert_allclose(D, B / d, rtol=1e-12)
    d[7] = np.nan
    D, _, residual, converged = _cg(Diagonal(d), B, 1e-10, 100)
    assert np.isnan(residual) and not converged


def test_a_part_below_float64_resolution_at_its_position_is_refused_as_such():
    # A unit sphere beside a sphere of 1e-9 at x = 1e6, where float64 numbers are 1.2e-10 apart:
    # refused as "went unstable ... use a smaller Time Step", which would not help.
    V, F = icosphere(4)
    both = np.vstack([V, V * 1e-9 + [1e6, 0, 0]])
    t = MeshTopology.from_triangles(len(both), np.vstack([F, F + len(V)]))
    with pytest.raises(ValueError, match=r"^implicit smoothing cannot smooth a part of the mesh that is too small for "
                                         r"where it is: its mean edge length, 8.4\de-11, is only 0.7\d* times the "
                                         r"spacing of float64 numbers at its coordinates \(1.16e-10 at 1e\+06\), so "
                                         r"rounding decides its shape; move it nearer the origin or scale it up$"):
        smooth_implicit(both, t)
    out, info = smooth_implicit(np.vstack([V, V * 1e-9 + [1.0, 0, 0]]), t)  # resolved at x = 1
    assert info.converged


@pytest.mark.parametrize("name", ["iterations", "cg_max_iterations"])
def test_counts_that_are_not_whole_numbers_are_refused(noisy_sphere, name):
    V, F, t = noisy_sphere
    for bad, shown in ((2.7, r"2.7 \(float\)"), (True, "True")):  # were read as 2 and 1
        with pytest.raises(TypeError, match=rf"^{name} must be a whole number, not {shown}$"):
            smooth_implicit(V, t, **{name: bad})


def test_a_part_shrunk_to_almost_nothing_is_counted():
    # Big steps collapse a small closed part (a sphere of radius r after a total time of r²/4):
    # an artist got only an Info line for a sphere smoothed to radius 0.
    from addon.core.implicit_smoothing import SHRUNK_SPREAD

    V, F = icosphere(2)
    t = MeshTopology.from_triangles(len(V), F)
    _, info = smooth_implicit(V, t, iterations=5, time_step=10.0)
    assert info.shrunk_parts == 1 and info.smallest_spread < SHRUNK_SPREAD
    _, info = smooth_implicit(V, t, iterations=1, time_step=1.0)
    assert info.shrunk_parts == 0 and 0.5 < info.smallest_spread < 1.0
    _, info = smooth_implicit(V, t, iterations=0)
    assert info.shrunk_parts == 0 and info.smallest_spread == 1.0

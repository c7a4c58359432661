"""Feature enhancement x* = x_out + α (x_in − x_out): identity at α = 1, boundary, reference, extremes."""

import numpy as np
import pytest

from addon.core import MeshTopology, count_flipped_triangles, enhance, smooth
from addon.core.enhancement import blend
from addon.core.primitives import icosphere
from reference import Reference, rel_inf

METHODS = ("UNIFORM", "COTAN")


def topo(V, F):
    return MeshTopology.from_polygons(len(V), F)


@pytest.fixture(scope="module")
def bumpy():
    V, F = icosphere(3)
    rng = np.random.default_rng(21)
    V = V * (1 + 0.03 * rng.standard_normal(len(V)))[:, None]
    return V, topo(V, F)


@pytest.mark.parametrize("method", METHODS)
def test_alpha_one_returns_input_exactly(bumpy, method):
    V, t = bumpy
    X = enhance(V, t, method, iterations=10, alpha=1.0)
    np.testing.assert_array_equal(X, V)
    assert X is not V
    w = np.linspace(0, 1, len(V))
    np.testing.assert_array_equal(enhance(V, t, method, iterations=3, alpha=1, weights=w), V)


@pytest.mark.parametrize("method", METHODS)
def test_alpha_zero_is_the_smoothed_mesh_and_linear_in_alpha(bumpy, method):
    V, t = bumpy
    S = smooth(V, t, method, iterations=6)
    np.testing.assert_array_equal(enhance(V, t, method, iterations=6, alpha=0.0), S)
    for alpha in (2.0, 3.5):
        X = enhance(V, t, method, iterations=6, alpha=alpha)
        np.testing.assert_allclose(X, S + alpha * (V - S), rtol=0, atol=1e-15)
        # amplification: the high-frequency band grows by exactly α
        np.testing.assert_allclose(X - S, alpha * (V - S), rtol=1e-12, atol=1e-15)


def test_defaults_are_cotan_10_iterations_alpha_2(bumpy):
    V, t = bumpy
    S = smooth(V, t, "COTAN", iterations=10, step=0.5)
    np.testing.assert_allclose(enhance(V, t), S + 2.0 * (V - S), rtol=0, atol=1e-15)


@pytest.mark.parametrize("method", METHODS)
def test_boundary_fixed(hemisphere, method):
    V, P = hemisphere
    t = topo(V, P)
    b = t.boundary_vertices
    X = enhance(V, t, method, iterations=10, alpha=4.0)
    np.testing.assert_array_equal(X[b], V[b])
    assert np.abs(X[~b] - V[~b]).max() > 1e-4


def test_pinned_vertices_stay(bumpy):
    V, t = bumpy
    w = np.ones(len(V))
    w[:50] = 0
    X = enhance(V, t, "COTAN", iterations=5, alpha=3.0, weights=w)
    np.testing.assert_array_equal(X[:50], V[:50])


@pytest.mark.parametrize("method", METHODS)
def test_bunny_against_reference(bunny_case, method):
    V, _, t, R = bunny_case
    X = enhance(V, t, method, iterations=10, alpha=2.0)
    Y = R.enhance(V, method, 10, 2.0)
    assert rel_inf(X, Y) < 1e-10
    assert rel_inf(X - V, Y - V) < 1e-10


def test_hemisphere_against_reference(hemisphere):
    V, P = hemisphere
    R = Reference(V, P)
    X = enhance(V, topo(V, P), "COTAN", iterations=3, alpha=2.5)
    assert rel_inf(X - V, R.enhance(V, "COTAN", 3, 2.5) - V) < 1e-10


@pytest.mark.parametrize("method", METHODS)
def test_enormous_alpha_and_iterations_stay_finite_and_report_flips(bumpy, method):
    V, t = bumpy
    for alpha, iterations in ((1e6, 10), (50.0, 500), (1e12, 50)):
        X = enhance(V, t, method, iterations=iterations, alpha=alpha)
        assert np.isfinite(X).all()
    X = enhance(V, t, method, iterations=10, alpha=1e6)
    assert count_flipped_triangles(V, X, t) > 0  # folding is reported, not hidden
    assert count_flipped_triangles(V, enhance(V, t, method, alpha=1.0), t) == 0


def test_nonfinite_or_overflowing_alpha_is_refused(bumpy):
    V, t = bumpy
    for alpha in (np.inf, -np.inf, np.nan):
        with pytest.raises(ValueError, match="alpha"):
            enhance(V, t, "COTAN", iterations=2, alpha=alpha)
    with pytest.raises(ValueError, match="alpha .*too large"):
        enhance(V * 1e10, t, "UNIFORM", iterations=2, alpha=1e300)
    with pytest.raises(ValueError, match="alpha"):
        blend(V, V * 0.5, np.nan)


def test_nonfinite_input_raises_with_count(bumpy):
    V, t = bumpy
    V = V.copy()
    V[4] = np.inf
    with pytest.raises(ValueError, match=r"\b1 vertex\b"):
        enhance(V, t)


def test_blend_identity_and_formula():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(2, 20, 3))
    np.testing.assert_array_equal(blend(A, B, 1.0), A)
    np.testing.assert_array_equal(blend(A, B, 0.0), B)
    np.testing.assert_allclose(blend(A, B, 2.0), 2 * A - B, rtol=0, atol=1e-15)


@pytest.mark.parametrize("s", [1e-7, 1e7])
def test_enhancement_commutes_with_scaling(bumpy, s):
    V, t = bumpy
    np.testing.assert_allclose(enhance(V * s, t, "COTAN", 5, 2.0) / s, enhance(V, t, "COTAN", 5, 2.0), atol=1e-12)


def test_repair_does_not_blame_the_enhancement_for_what_smoothing_alone_flips(bunny_case):
    from addon.core.enhancement import enhance_and_repair
    from addon.core.quality import flipped_triangles

    V, _, t, _ = bunny_case
    X = np.asarray(V, dtype=np.float32).astype(np.float64)  # as Blender stores it
    # On the bunny three uniform iterations alone turn a few slivers over: no enhancement needed.
    alone = smooth(X, t, "UNIFORM", 3, 0.5)
    assert flipped_triangles(X, alone, t).sum() > 0
    # With α = 1 the enhancement is the identity: both rounds are kept, and they are exactly the
    # uniform repair iterations.
    out, log = enhance_and_repair(X, t, rounds=2, alpha=1.0, repair_iterations=3, max_extra_repair=0)
    assert [entry["kept"] for entry in log] == [True, True]
    assert log[0]["flipped_by_smoothing_alone"] > 0 and log[0]["flipped_after_repair"] == 0
    np.testing.assert_array_equal(out, smooth(alone, t, "UNIFORM", 3, 0.5))
    # The Figure 7 defaults work on it too.
    out, log = enhance_and_repair(X, t)
    assert all(entry["kept"] for entry in log) and np.abs(out - X).max() > 0


def _unrepairable_grid():
    """A bumpy open grid on which α = 30 folds triangles one repair iteration cannot mend."""
    rng = np.random.default_rng(0)
    nx = ny = 20
    gx, gy = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    V = np.c_[gx.ravel(), gy.ravel(), 0.3 * rng.standard_normal(nx * ny)]
    quads = [[i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1]
             for i in range(nx - 1) for j in range(ny - 1)]
    return V, MeshTopology.from_polygons(len(V), quads)


def test_enhance_and_repair_returns_a_new_array_when_no_round_is_kept(bumpy):
    # It returned the caller's own array: writing into the result changed the input.
    from addon.core.enhancement import enhance_and_repair

    V, t = _unrepairable_grid()
    before = V.copy()
    out, log = enhance_and_repair(V, t, rounds=2, alpha=30.0, repair_iterations=1, max_extra_repair=0)
    assert [entry["kept"] for entry in log] == [False]
    assert out is not V and not np.shares_memory(out, V)
    np.testing.assert_array_equal(out, before)
    out[:] = 0.0
    np.testing.assert_array_equal(V, before)
    W, tw = bumpy
    out, log = enhance_and_repair(W, tw, rounds=0)
    assert log == [] and not np.shares_memory(out, W)
    np.testing.assert_array_equal(out, W)


@pytest.mark.parametrize("name", ["rounds", "repair_iterations", "max_extra_repair"])
def test_enhance_and_repair_refuses_negative_or_fractional_counts(bumpy, name):
    from addon.core.enhancement import enhance_and_repair

    V, t = bumpy
    with pytest.raises(ValueError, match=rf"^{name} must be 0 or more, not -1$"):
        enhance_and_repair(V, t, **{name: -1})
    with pytest.raises(TypeError, match=rf"^{name} must be a whole number, not 2.5 \(float\)$"):
        enhance_and_repair(V, t, **{name: 2.5})
    with pytest.raises(TypeError, match=rf"^{name} must be a whole number, not True$"):
        enhance_and_repair(V, t, **{name: True})


def test_an_iteration_count_that_is_not_a_whole_number_is_refused(bumpy):
    V, t = bumpy
    for bad, shown in ((2.7, r"2.7 \(float\)"), (True, "True")):  # ran as 2 and 1
        with pytest.raises(TypeError, match=rf"^iterations must be a whole number, not {shown}$"):
            enhance(V, t, iterations=bad)


def test_an_alpha_that_takes_the_result_beyond_what_the_core_takes_is_refused(bumpy):
    # alpha=1e300 on a unit sphere returned coordinates of about 2.5e299.
    V, t = bumpy
    with pytest.raises(ValueError, match=r"^alpha 1e\+300 is too large: \d+ vertices would get coordinates beyond 1e60 "
                                         r"\(up to \d\.\d+e\+299\), more than Lapis computes with; use a smaller alpha$"):
        enhance(V, t, alpha=1e300)
    assert np.isfinite(enhance(V, t, alpha=1e20)).all()

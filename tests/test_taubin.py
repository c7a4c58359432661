"""Taubin λ|μ smoothing: no shrinkage, noise removal, fixed vertices, weights, parameters."""

import numpy as np
import pytest

from addon.core import MeshTopology, smooth, smooth_uniform
from addon.core.implicit_smoothing import enclosed_volume
from addon.core.primitives import grid_plane, icosphere
from addon.core.taubin import smooth_taubin, taubin_mu

METHODS = ("UNIFORM", "COTAN")


def topo(V, F):
    return MeshTopology.from_polygons(len(V), F)


@pytest.fixture(scope="module")
def noisy_sphere():
    """Unit icosphere (2562 vertices) with radial Gaussian noise of 1 % of the radius."""
    V, F = icosphere(4)
    rng = np.random.default_rng(7)
    V = V * (1.0 + 0.01 * rng.standard_normal(len(V)))[:, None]
    return V, F, topo(V, F)


def radial_error(V):
    """RMS distance to the analytic unit sphere."""
    return float(np.sqrt(np.mean((np.linalg.norm(V, axis=1) - 1.0) ** 2)))


def test_default_mu():
    assert taubin_mu() == pytest.approx(1.0 / (0.1 - 2.0), rel=1e-15)
    assert taubin_mu() == pytest.approx(-0.5263157894736842)
    assert taubin_mu() < -0.5


@pytest.mark.parametrize("method", METHODS)
def test_taubin_shrinks_far_less_than_plain_smoothing(noisy_sphere, method):
    V, F, t = noisy_sphere
    v0 = enclosed_volume(V, t)
    X = smooth_taubin(V, t, method, iterations=10)
    P = smooth(V, t, method, iterations=10)
    taubin_change = abs(enclosed_volume(X, t) / v0 - 1.0)
    plain_change = abs(enclosed_volume(P, t) / v0 - 1.0)
    assert plain_change > 0.01  # plain smoothing visibly shrinks the sphere
    assert taubin_change < plain_change / 10
    r = np.linalg.norm(X, axis=1).mean()
    assert abs(r - np.linalg.norm(V, axis=1).mean()) < 0.005


@pytest.mark.parametrize("method", METHODS)
def test_taubin_removes_noise(noisy_sphere, method):
    V, F, t = noisy_sphere
    before = radial_error(V)
    X = smooth_taubin(V, t, method, iterations=10)
    after = radial_error(X)
    assert after < before / 2  # closer to the analytic sphere than the noisy input
    # plain smoothing is further from the true sphere: it removes noise but shrinks
    assert after < radial_error(smooth(V, t, method, iterations=10))
    # spread of the radius (noise without the shrinkage) also drops
    assert np.linalg.norm(X, axis=1).std() < np.linalg.norm(V, axis=1).std() / 2


def test_equals_alternating_explicit_steps(noisy_sphere):
    V, F, t = noisy_sphere
    lam, mu = 0.5, taubin_mu(0.5, 0.1)
    X = V
    for _ in range(3):
        X = smooth_uniform(smooth_uniform(X, t, 1, lam), t, 1, mu)
    np.testing.assert_allclose(smooth_taubin(V, t, "UNIFORM", 3), X, rtol=0, atol=1e-14)


@pytest.mark.parametrize("method", METHODS)
def test_boundary_fixed_bit_exact(hemisphere, method):
    V, P = hemisphere
    t = topo(V, P)
    b = t.boundary_vertices
    assert b.any()
    X = smooth_taubin(V, t, method, iterations=10)
    np.testing.assert_array_equal(X[b], V[b])
    assert np.abs(X[~b] - V[~b]).max() > 1e-5


@pytest.mark.parametrize("method", METHODS)
def test_nonmanifold_and_unused_fixed(method):
    V, F = icosphere(2)
    F = np.vstack((F, F[:1]))  # non-manifold edges around face 0
    V = np.vstack((V * 1.01, [[3.0, 3.0, 3.0]]))
    t = topo(V, F)
    X = smooth_taubin(V, t, method, iterations=5)
    fixed = t.fixed_vertices
    assert fixed.sum() == 4
    np.testing.assert_array_equal(X[fixed], V[fixed])


@pytest.mark.parametrize("method", METHODS)
def test_weights_pin_and_scale(noisy_sphere, method):
    V, F, t = noisy_sphere
    w = np.ones(len(V))
    pinned = np.arange(len(V)) % 3 == 0
    w[pinned] = 0.0
    X = smooth_taubin(V, t, method, iterations=4, weights=w)
    np.testing.assert_array_equal(X[pinned], V[pinned])
    assert np.abs(X[~pinned] - V[~pinned]).max() > 1e-4
    # one iteration with weight ½ everywhere moves half as far in each step: compare with explicit
    half = np.full(len(V), 0.5)
    X = smooth_taubin(V, t, method, iterations=1, weights=half)
    mu = taubin_mu()
    Y = smooth(smooth(V, t, method, 1, 0.25), t, method, 1, 0.5 * mu)
    np.testing.assert_allclose(X, Y, rtol=0, atol=1e-14)


@pytest.mark.parametrize("method", METHODS)
def test_plane_stays_plane(method):
    V, F = grid_plane(15, 12, jitter=0.2, seed=3)
    t = topo(V, F)
    X = smooth_taubin(V, t, method, iterations=10)
    np.testing.assert_array_equal(X[:, 2], 0.0)
    b = t.boundary_vertices
    np.testing.assert_array_equal(X[b], V[b])


def test_jacobi_order_independent(noisy_sphere):
    V, F, t = noisy_sphere
    perm = np.random.default_rng(1).permutation(len(V))
    inv = np.argsort(perm)
    Vp = V[perm]
    Fp = inv[F]
    for method in METHODS:
        X = smooth_taubin(V, t, method, iterations=3)
        Xp = smooth_taubin(Vp, topo(Vp, Fp), method, iterations=3)
        np.testing.assert_allclose(Xp, X[perm], rtol=0, atol=1e-13)


def test_input_untouched_and_zero_iterations(noisy_sphere):
    V, F, t = noisy_sphere
    V0 = V.copy()
    X = smooth_taubin(V, t, iterations=0)
    np.testing.assert_array_equal(X, V)
    assert X is not V
    smooth_taubin(V, t, "COTAN", iterations=2)
    np.testing.assert_array_equal(V, V0)


def test_progress_called_per_iteration(noisy_sphere):
    V, F, t = noisy_sphere
    calls = []
    smooth_taubin(V, t, iterations=3, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(1, 3), (2, 3), (3, 3)]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"lam": 0.0},
        {"lam": -0.5},
        {"lam": float("nan")},
        {"pass_band": 0.0},
        {"pass_band": 2.0},  # = 1/λ: μ would be infinite
        {"pass_band": -0.1},
        {"mu": -0.4},  # |μ| ≤ λ would shrink
        {"mu": float("inf")},
        {"iterations": -1},
        {"method": "VORONOI"},
    ],
)
def test_invalid_parameters_raise(noisy_sphere, kwargs):
    V, F, t = noisy_sphere
    with pytest.raises(ValueError):
        smooth_taubin(V, t, **kwargs)


def test_non_finite_input_raises(noisy_sphere):
    V, F, t = noisy_sphere
    V = V.copy()
    V[5, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        smooth_taubin(V, t)


def test_divergence_is_refused(noisy_sphere):
    V, F, t = noisy_sphere
    with pytest.raises(ValueError, match="unstable"):  # refused before it starts: see below
        smooth_taubin(V, t, iterations=200, lam=1e150, mu=-2e150)


def test_gains_are_the_transfer_functions_extremes():
    from addon.core.taubin import taubin_gains, taubin_mu

    k = np.linspace(0.0, 2.0, 200_001)
    for lam, pass_band in [(0.5, 0.1), (0.5, 0.99), (0.33, 0.05), (0.69, 0.1), (1.0, 0.1)]:
        mu = taubin_mu(lam, pass_band)
        f = (1 - lam * k) * (1 - mu * k)
        peak, finest = taubin_gains(lam, mu)
        assert peak == pytest.approx(f.max(), rel=1e-9) and finest == pytest.approx(abs(f[-1]), rel=1e-12)
    # The defaults' boost, in closed form: 1 + (λ + μ)² / (4 λ |μ|).
    mu = taubin_mu(0.5, 0.1)
    assert taubin_gains(0.5, mu)[0] == pytest.approx(1 + (0.5 + mu) ** 2 / (4 * 0.5 * -mu), rel=1e-12)


@pytest.mark.parametrize("lam, stable", [(0.5, True), (0.69, True), (0.71, False), (1.0, False)])
def test_a_step_that_would_grow_the_finest_detail_is_refused(noisy_sphere, lam, stable):
    # With k_PB = 0.1, |f(2)| = |(1 - 2λ)(1 - 2μ)| passes 1 near λ = 0.7: beyond it the finest
    # detail grows every iteration (λ = 1: x3.2), and 50 iterations blew a mesh up 100-fold.
    V, F, t = noisy_sphere
    if stable:
        X = smooth_taubin(V, t, iterations=50, lam=lam, pass_band=0.1)
        assert np.ptp(X, axis=0).max() < 1.01 * np.ptp(V, axis=0).max()
    else:
        with pytest.raises(ValueError, match=r"unstable: the finest detail grows .*; use a step of at most 0\.69$"):
            smooth_taubin(V, t, iterations=50, lam=lam, pass_band=0.1)


def test_the_largest_stable_step_is_where_the_finest_detail_stops_growing():
    # The refusal says which step would do: a smaller pass band barely helps (the limit is 1/√2).
    from addon.core.taubin import largest_stable_step, taubin_gains, taubin_mu

    for pass_band in (0.001, 0.01, 0.1, 0.5, 0.99):
        lam = largest_stable_step(pass_band)
        assert 0.5 < lam < 1 / np.sqrt(2)
        assert taubin_gains(lam, taubin_mu(lam, pass_band))[1] <= 1.0
        assert taubin_gains(lam + 1e-9, taubin_mu(lam + 1e-9, pass_band))[1] > 1.0
    assert largest_stable_step(0.001) == pytest.approx(1 / np.sqrt(2), abs=1e-3)
    with pytest.raises(ValueError, match="pass band"):
        largest_stable_step(0.0)


@pytest.mark.parametrize("method", ["UNIFORM", "COTAN"])
def test_an_iteration_count_that_is_not_a_whole_number_is_refused(method):
    V, F = icosphere(1)
    t = topo(V, F)
    for bad, shown in ((2.7, r"2.7 \(float\)"), (True, "True")):  # ran as 2 and 1
        with pytest.raises(TypeError, match=rf"^iterations must be a whole number, not {shown}$"):
            smooth_taubin(V, t, method, iterations=bad)
    np.testing.assert_array_equal(smooth_taubin(V, t, method, iterations=np.int32(2)), smooth_taubin(V, t, method, iterations=2))

"""Smoothing: Jacobi steps, cotan vs uniform behavior, planes, boundary, weights, reference, robustness."""

import numpy as np
import pytest

from addon.core import MeshTopology, smooth, smooth_cotan, smooth_uniform
from addon.core.laplace import triangle_geometry
from addon.core.primitives import grid_plane, icosphere
from reference import Reference, rel_inf

METHODS = ("UNIFORM", "COTAN")


def topo(V, F):
    return MeshTopology.from_polygons(len(V), F)


def jittered_sphere(subdivisions=3, amplitude=0.2, seed=0):
    """Points of an icosphere moved *along* the unit sphere: irregular sampling, exact sphere."""
    V, F = icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=V.shape) * amplitude * 1.1 / 2**subdivisions
    d -= np.einsum("ij,ij->i", d, V)[:, None] * V
    V = V + d
    return V / np.linalg.norm(V, axis=1, keepdims=True), F


def tangential_to_normal_ratio(V0, V1):
    D = V1 - V0
    n = V0 / np.linalg.norm(V0, axis=1, keepdims=True)
    dn = np.einsum("ij,ij->i", D, n)
    dt = D - dn[:, None] * n
    return np.linalg.norm(dt, axis=1).sum() / np.abs(dn).sum()


def test_cotan_moves_along_normal_uniform_also_tangentially():
    V, F = jittered_sphere()
    t = topo(V, F)
    r_uniform = tangential_to_normal_ratio(V, smooth_uniform(V, t, iterations=1))
    r_cotan = tangential_to_normal_ratio(V, smooth_cotan(V, t, iterations=1))
    assert r_uniform > 1.0  # the jitter makes uniform smoothing slide vertices along the surface
    assert r_cotan < 0.1
    assert r_cotan < r_uniform / 20
    # both shrink the sphere (move inwards)
    for X in (smooth_uniform(V, t, 1), smooth_cotan(V, t, 1)):
        assert np.all(np.linalg.norm(X, axis=1) < 1.0)


@pytest.mark.parametrize("jitter", [0.0, 0.24])
def test_one_cotan_step_on_a_plane_moves_nothing(jitter):
    V, F = grid_plane(20, 17, jitter=jitter, seed=4)
    assert np.all(triangle_geometry(V, F).normal[:, 2] > 0)  # an embedded (unfolded) plane
    t = topo(V, F)
    X = smooth_cotan(V, t, iterations=1)
    assert np.abs(X - V).max() < 1e-12  # interior: the cotan Laplacian of a plane is zero
    b = t.boundary_vertices
    np.testing.assert_array_equal(X[b], V[b])  # boundary: fixed, bit-exact
    U = smooth_uniform(V, t, iterations=1)
    np.testing.assert_array_equal(U[:, 2], 0.0)  # stays in the plane
    if jitter:
        assert np.abs(U - V).max() > 1e-3  # but uniform slides irregular vertices


@pytest.mark.parametrize("method", METHODS)
def test_boundary_fixed_bit_exact(hemisphere, method):
    V, P = hemisphere
    t = topo(V, P)
    b = t.boundary_vertices
    X = smooth(V, t, method, iterations=25)
    np.testing.assert_array_equal(X[b], V[b])
    assert np.abs(X[~b] - V[~b]).max() > 1e-4  # the interior did move


@pytest.mark.parametrize("method", METHODS)
def test_fixed_vertices_never_move(method):
    V, F = icosphere(2)
    F = np.vstack((F, F[:1]))  # non-manifold edges around face 0
    V = np.vstack((V, [[3.0, 3.0, 3.0]]))  # an unreferenced vertex
    t = topo(V, F)
    X = smooth(V, t, method, iterations=5)
    fixed = t.fixed_vertices
    assert fixed.sum() == 4
    np.testing.assert_array_equal(X[fixed], V[fixed])
    assert np.all(np.abs(X[~fixed] - V[~fixed]).max(axis=1) > 0)


def test_uniform_step_is_the_neighbour_average_at_lambda_one():
    V, F = jittered_sphere(2)
    t = topo(V, F)
    X = smooth_uniform(V, t, iterations=1, step=1.0)
    e = t.edges
    A = np.zeros((len(V), len(V)))
    A[e[:, 0], e[:, 1]] = A[e[:, 1], e[:, 0]] = 1
    np.testing.assert_allclose(X, A @ V / A.sum(1)[:, None], rtol=0, atol=1e-15)


@pytest.mark.parametrize("method", METHODS)
def test_jacobi_iterations_compose(method):
    """k iterations = k single steps, each from the previous state (cotan weights recomputed)."""
    V, F = jittered_sphere(2, seed=2)
    t = topo(V, F)
    X = V
    for _ in range(3):
        X = smooth(X, t, method, iterations=1)
    np.testing.assert_array_equal(smooth(V, t, method, iterations=3), X)


@pytest.mark.parametrize("method", METHODS)
def test_hemisphere_against_reference_several_iterations(hemisphere, method):
    V, P = hemisphere
    t = topo(V, P)
    R = Reference(V, P)
    for k in (1, 4):
        X = smooth(V, t, method, iterations=k)
        Y = R.smooth(V, method, k)
        assert np.abs(X - Y).max() < 1e-10 * np.abs(V).max()


def test_cotan_weights_are_recomputed_every_iteration(hemisphere):
    """Freezing the first iteration's weights gives a measurably different result."""
    V, P = hemisphere
    t = topo(V, P)
    R = Reference(V, P)
    C0 = R.cotan_matrix(V)
    W0 = np.asarray(C0.sum(1)).ravel()
    X = V.copy()
    move = ~t.fixed_vertices
    for _ in range(5):
        X[move] += 0.5 * ((C0 @ X - W0[:, None] * X) / W0[:, None])[move]
    ours = smooth_cotan(V, t, iterations=5)
    assert np.abs(ours - R.smooth(V, "COTAN", 5)).max() < 1e-12
    assert np.abs(ours - X).max() > 1e-8


@pytest.mark.parametrize("step", ["UNIFORM", "COTAN"])
def test_bunny_one_step_against_reference(bunny_case, step):
    V, _, t, R = bunny_case
    X = smooth(V, t, step, iterations=1)
    Y = R.smooth(V, step, 1)
    assert rel_inf(X, Y) < 1e-10
    # compare the displacements too: far smaller than positions, so a stricter check
    assert rel_inf(X - V, Y - V) < 1e-10


@pytest.mark.parametrize("method", METHODS)
def test_weights_mask(method):
    V, F = jittered_sphere(2, seed=5)
    t = topo(V, F)
    full = smooth(V, t, method, iterations=1)
    w = np.ones(len(V))
    w[::3] = 0.0
    w[1::3] = 0.5
    X = smooth(V, t, method, iterations=1, weights=w)
    np.testing.assert_array_equal(X[::3], V[::3])  # pinned, bit-exact
    np.testing.assert_allclose(X[1::3] - V[1::3], 0.5 * (full[1::3] - V[1::3]), rtol=1e-12, atol=1e-17)
    np.testing.assert_array_equal(X[2::3], full[2::3])
    # out-of-range weights are clipped: >1 → 1, <0 → 0 (NaN is refused: test_non_finite_weights_are_refused)
    w2 = np.where(w == 1.0, 7.0, w)
    w2[::3] = -1.0
    np.testing.assert_array_equal(smooth(V, t, method, iterations=1, weights=w2), X)
    with pytest.raises(ValueError, match="weights"):
        smooth(V, t, method, weights=np.ones(len(V) - 1))


@pytest.mark.parametrize("method", METHODS)
def test_input_not_modified_and_zero_iterations(method):
    V, F = jittered_sphere(1)
    t = topo(V, F)
    V0 = V.copy()
    X = smooth(V, t, method, iterations=10)
    np.testing.assert_array_equal(V, V0)
    assert not np.array_equal(X, V)
    Z = smooth(V, t, method, iterations=0)
    np.testing.assert_array_equal(Z, V)
    assert Z is not V and Z.dtype == np.float64


def test_progress_callback():
    V, F = icosphere(1)
    calls = []
    smooth_cotan(V, topo(V, F), iterations=4, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]


def test_defaults_and_dispatch():
    V, F = jittered_sphere(1)
    t = topo(V, F)
    np.testing.assert_array_equal(smooth(V, t), smooth_uniform(V, t, iterations=10, step=0.5))
    np.testing.assert_array_equal(smooth(V, t, "COTAN"), smooth_cotan(V, t, iterations=10, step=0.5))
    with pytest.raises(ValueError, match="method"):
        smooth(V, t, "GAUSSIAN")


@pytest.mark.parametrize("method", METHODS)
def test_enormous_iteration_counts_stay_finite(method):
    V, F = jittered_sphere(1, amplitude=0.4, seed=9)
    rng = np.random.default_rng(1)
    V = V + 0.05 * rng.normal(size=V.shape)
    t = topo(V, F)
    X = smooth(V, t, method, iterations=3000)
    assert np.isfinite(X).all()
    # a closed mesh contracts; it never explodes
    assert np.abs(X - V.mean(0)).max() <= np.abs(V - V.mean(0)).max() * 1.0001


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_meshes_smooth_finite(method):
    V, F = icosphere(1)
    cases = [
        (np.zeros((0, 3)), []),
        (np.eye(3), [[0, 1, 2]]),
        (np.zeros((3, 3)), [[0, 1, 2]]),
        (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), [[0, 1, 2]]),
    ]
    Vc = V.copy()
    Vc[F[0, 1]] = Vc[F[0, 0]]  # coincident vertices
    cases.append((Vc, F))
    Vz = V.copy()
    Vz[np.unique(F[(F == 0).any(1)])] = V[0]  # a whole fan collapsed to one point
    cases.append((Vz, F))
    for Vd, Fd in cases:
        t = topo(Vd, Fd)
        X = smooth(Vd, t, method, iterations=20)
        assert X.shape == Vd.shape and np.isfinite(X).all()
        np.testing.assert_array_equal(X[t.fixed_vertices], Vd[t.fixed_vertices])


def test_vertex_with_no_positive_weight_sum_does_not_move():
    """Cotan step: a vertex whose weight sum is ≤ 0 (all triangles degenerate) stays put."""
    V, F = icosphere(1)
    V = V.copy()
    fan = np.unique(F[(F == 0).any(1)])
    V[fan] = V[0]
    t = topo(V, F)
    X = smooth_cotan(V, t, iterations=1)
    np.testing.assert_array_equal(X[0], V[0])
    assert np.isfinite(X).all()


@pytest.mark.parametrize("method", METHODS)
def test_nonfinite_input_and_bad_parameters_raise(method):
    V, F = icosphere(1)
    t = topo(V, F)
    Vb = V.copy()
    Vb[[0, 5], 0] = np.nan
    with pytest.raises(ValueError, match=r"\b2 vertices\b"):
        smooth(Vb, t, method)
    for step in (np.nan, np.inf):
        with pytest.raises(ValueError, match="step"):
            smooth(V, t, method, step=step)
    with pytest.raises(ValueError, match="iterations"):
        smooth(V, t, method, iterations=-1)


def test_absurd_step_refused_not_inf():
    V, F = jittered_sphere(1)
    t = topo(V, F)
    with pytest.raises(ValueError, match="diverged"):
        smooth_uniform(V, t, iterations=200, step=1e200)


@pytest.mark.parametrize("s", [1e-7, 1e7])
@pytest.mark.parametrize("method", METHODS)
def test_smoothing_commutes_with_scaling(method, s):
    V, F = jittered_sphere(2, seed=3)
    t = topo(V, F)
    np.testing.assert_allclose(smooth(V * s, t, method, 3) / s, smooth(V, t, method, 3), rtol=0, atol=1e-12)
    assert triangle_geometry(V * s, t.triangles).valid.all()


@pytest.mark.parametrize("chunk", [7, 16384])
@pytest.mark.parametrize("mesh", ["bunny", "hemisphere", "fandisk"])
def test_uniform_pull_plan_matches_the_scatter_sums(request, monkeypatch, mesh, chunk):
    """The iterations' gather plan (valence groups, chunked) gives the Laplacian of neighbour sums
    scattered with ``bincount`` over the edge table, in both directions."""
    from addon.core import gather, laplace

    monkeypatch.setattr(gather, "CHUNK_ROWS", chunk)
    V, P = request.getfixturevalue(mesh)
    V = np.vstack((V, [[9.0, 9.0, 9.0]]))  # an isolated vertex: no neighbors, L = 0
    t = topo(V, P)
    target = np.concatenate((t.edges[:, 0], t.edges[:, 1]))
    source = np.concatenate((t.edges[:, 1], t.edges[:, 0]))
    valence = np.bincount(target, minlength=len(V))
    sums = np.stack([np.bincount(target, weights=V[source, c], minlength=len(V)) for c in range(3)], axis=1)
    push = np.where(valence[:, None] > 0, sums / np.maximum(valence, 1)[:, None] - V, 0.0)
    pull, defined = laplace.uniform_laplacian_points(V, t, laplace.Workspace())
    np.testing.assert_array_equal(defined, valence > 0)
    assert not defined[-1] and np.all(pull[-1] == 0.0)
    assert len({d for d, *_ in laplace.uniform_plan(t).chunks}) > 1 or mesh == "fandisk"
    np.testing.assert_allclose(pull, push, rtol=0, atol=1e-14 * np.abs(V).max())


@pytest.mark.parametrize("pinned", [False, True])
@pytest.mark.parametrize("mesh", ["bunny", "hemisphere", "fandisk"])
def test_cotan_iterations_in_plan_order_match_the_direction_pull(request, monkeypatch, mesh, pinned):
    """The Laplace-Beltrami iterations (positions in plan order, each chunk's vertices updated as
    soon as they are summed, in several parts and small chunks) give the same bits as Jacobi steps
    with :func:`cotan_direction_pull`, Taubin's two steps too; an isolated vertex, a boundary and
    pinned vertices stay bit-exact; a vertex with no positive weight sum takes the masked path."""
    from addon.core import gather, laplace, parallel, smoothing

    monkeypatch.setattr(gather, "CHUNK_ROWS", 37)
    monkeypatch.setattr(parallel, "MIN_PART_ITEMS", 500)  # several parts, run on the threads
    monkeypatch.setattr(laplace, "THREADED_BLOCK_TRIANGLES", 300)
    V, P = request.getfixturevalue(mesh)
    rng = np.random.default_rng(5)
    V = np.vstack((V, [[9.0, 9.0, 9.0]]))  # an isolated vertex: no corner, no sum
    V[:-1] += rng.normal(scale=0.2 * np.median(np.abs(np.diff(V[:-1], axis=0))), size=(len(V) - 1, 3))
    P = [list(p) for p in P]
    flat = P[len(P) // 2][:3]  # a degenerate triangle: its corners on one line
    V[flat[2]] = 0.5 * (V[flat[0]] + V[flat[1]])
    t = topo(V, P)
    centre = int(np.flatnonzero(~t.fixed_vertices)[len(V) // 3])
    V[np.unique(t.triangles[(t.triangles == centre).any(axis=1)])] = V[centre]  # its fan collapsed
    W = laplace.vertex_sums(np.ascontiguousarray(V.T), t.corners_by_triangle_corner, ("cotan",))["cotan"][1]
    assert W[centre] <= 0.0
    assert len(parallel.part_slices(t.n_triangles)) > 1
    weights = rng.uniform(size=len(V)) * (rng.uniform(size=len(V)) > 0.2) if pinned else None
    diverged = ("diverged", "")

    def direction_of(X, work):
        return laplace.cotan_direction_pull(X, t, work)

    for steps in [(0.5,), (0.5, -0.53)]:
        expected = smoothing._iterate_steps(V, t, 3, steps, weights, None, direction_of, diverged)
        got = smoothing._iterate_cotan(V, t, 3, steps, weights, None, diverged)
        np.testing.assert_array_equal(got, expected)
    still = t.fixed_vertices | (np.zeros(len(V), bool) if weights is None else weights == 0)
    assert still[-1] and (mesh != "hemisphere" or t.boundary_vertices.any())
    np.testing.assert_array_equal(got[still], V[still])


def test_uniform_a_vertex_without_neighbours_stays():
    """A polygon that repeats one vertex gives it no edge: L_U = 0 there, so it never moves (even
    on a plain MeshTopology, where it is not a fixed vertex)."""
    V, F = icosphere(1)
    V = np.vstack((V, [[5.0, 5.0, 5.0]]))
    F = np.vstack((F, [[len(V) - 1] * 3]))
    t = MeshTopology(len(V), F.reshape(-1), np.full(len(F), 3))
    assert t.valence[-1] == 0 and not t.fixed_vertices[-1]
    X = smooth_uniform(V, t, iterations=3)
    np.testing.assert_array_equal(X[-1], V[-1])
    assert np.abs(X[:-1] - V[:-1]).max() > 1e-3


@pytest.mark.parametrize("call", ["UNIFORM", "COTAN", "clamped"])
def test_an_iteration_count_that_is_not_a_whole_number_is_refused(call):
    # iterations=2.7 ran 2 iterations and True ran 1, silently.
    from addon.core.clamped import smooth_cotan_clamped

    V, F = icosphere(1)
    t = topo(V, F)
    run = {"UNIFORM": lambda it: smooth(V, t, "UNIFORM", it), "COTAN": lambda it: smooth(V, t, "COTAN", it),
           "clamped": lambda it: smooth_cotan_clamped(V, t, it)}[call]
    for bad, shown in ((2.7, r"2.7 \(float\)"), (2.0, r"2.0 \(float\)"), (True, "True"), ("3", r"'3' \(str\)"),
                       (None, r"None \(NoneType\)")):
        with pytest.raises(TypeError, match=rf"^iterations must be a whole number, not {shown}$"):
            run(bad)
    with pytest.raises(ValueError, match=r"^iterations must be 0 or more, not -1$"):
        run(-1)
    np.testing.assert_array_equal(run(np.int64(2)), run(2))


@pytest.mark.parametrize("method", METHODS)
def test_a_result_beyond_what_the_core_takes_is_refused(method):
    # step=1e10 returned coordinates of 6e99, which every core function then refused as input.
    from addon.core.laplace import MAX_COORDINATE

    V, F = jittered_sphere(2)
    t = topo(V, F)
    with pytest.raises(ValueError, match=r"^smoothing diverged \(step 1e\+10, 10 iterations\): \d+ vertices would get "
                                         r"coordinates beyond 1e60 \(up to \d\.\d+e\+\d+\), more than Lapis computes "
                                         r"with; use a step between 0 and 1$"):
        smooth(V, t, method, 10, step=1e10)
    assert np.abs(smooth(V, t, method, 2, step=1e10)).max() < MAX_COORDINATE  # (within range: returned)


@pytest.mark.parametrize("call", ["UNIFORM", "COTAN", "enhance", "taubin", "implicit"])
def test_non_finite_weights_are_refused(call):
    # A NaN weight was taken as 0 (pinned), silently; complex weights lost their imaginary parts.
    from addon.core import enhance, smooth_implicit, smooth_taubin

    V, F = icosphere(1)
    t = topo(V, F)
    run = {"UNIFORM": lambda w: smooth(V, t, "UNIFORM", weights=w), "COTAN": lambda w: smooth(V, t, "COTAN", weights=w),
           "enhance": lambda w: enhance(V, t, weights=w), "taubin": lambda w: smooth_taubin(V, t, weights=w),
           "implicit": lambda w: smooth_implicit(V, t, weights=w)[0]}[call]
    w = np.ones(len(V))
    w[[3, 9]] = np.nan
    with pytest.raises(ValueError, match=r"^2 weights are NaN or infinite; weights must be numbers from 0 \(pinned\) to "
                                         r"1 \(moves fully\)$"):
        run(w)
    w[9] = 1.0
    w[3] = np.inf
    with pytest.raises(ValueError, match=r"^1 weight is NaN or infinite"):
        run(w)
    for bad, dtype in ((np.ones(len(V), complex), "complex128"), (["a"] * len(V), "<U1"), ([None] * len(V), "object")):
        with pytest.raises(TypeError, match=rf"^weights must be real numbers, not values of dtype {dtype}$"):
            run(bad)
    np.testing.assert_array_equal(run(np.ones(len(V), bool)), run(None))  # a selection mask is fine

"""addon.core.parallel: parts depend on the size only, and threaded kernels give the single-part numbers."""

import numpy as np
import pytest

from addon.core import laplace, parallel
from addon.core.parallel import map_parts, part_slices, sum_parts
from addon.core.smoothing import smooth_cotan
from reference import rel_inf


@pytest.mark.parametrize("count", [0, 1, 199_999, 200_000, 400_001, 2_000_000, 10_000_000])
def test_parts_cover_the_range_in_order(count):
    parts = part_slices(count)
    assert 1 <= len(parts) <= parallel.MAX_PARTS
    assert parts[0].start == 0 and parts[-1].stop == count
    assert all(a.stop == b.start for a, b in zip(parts, parts[1:]))
    sizes = [p.stop - p.start for p in parts]
    assert max(sizes) - min(sizes) <= 1
    if len(parts) > 1:
        assert min(sizes) >= parallel.MIN_PART_ITEMS


def test_map_and_sum_keep_part_order():
    arrays = map_parts(lambda p: np.full(3, float(p)), range(4))
    assert [a[0] for a in arrays] == [0.0, 1.0, 2.0, 3.0]
    assert sum_parts(arrays).tolist() == [6.0, 6.0, 6.0]


@pytest.fixture
def small_parts(monkeypatch):
    """The bunny (69k triangles) cut into 4 parts of several blocks each, as a 1M mesh would be."""
    monkeypatch.setattr(parallel, "MIN_PART_ITEMS", 10_000)
    monkeypatch.setattr(laplace, "THREADED_BLOCK_TRIANGLES", 4096)


def test_threaded_cotan_smoothing_matches_the_reference(bunny_case, small_parts):
    V, _, t, R = bunny_case
    assert len(part_slices(t.n_triangles)) == 4
    X = smooth_cotan(V, t, iterations=2)
    assert rel_inf(X - V, R.smooth(V, "COTAN", 2) - V) < 1e-10


def test_threaded_results_do_not_depend_on_the_number_of_threads(bunny_case, small_parts, monkeypatch):
    V, _, t, _ = bunny_case
    threaded = smooth_cotan(V, t, iterations=2)
    monkeypatch.setattr(parallel, "THREADS", 1)
    np.testing.assert_array_equal(smooth_cotan(V, t, iterations=2), threaded)


def test_parts_change_only_the_rounding(bunny_case, small_parts, monkeypatch):
    V, _, t, _ = bunny_case
    parted = smooth_cotan(V, t, iterations=1)
    monkeypatch.setattr(parallel, "MIN_PART_ITEMS", 10**9)
    single = smooth_cotan(V, t, iterations=1)
    assert rel_inf(parted - V, single - V) < 1e-13


@pytest.mark.parametrize("area", ["barycentric", "voronoi"])
@pytest.mark.parametrize("parted", [False, True])
@pytest.mark.parametrize("pulled", [False, True])
def test_vertex_sums_match_the_whole_mesh_functions(bunny_case, monkeypatch, area, parted, pulled):
    if parted:
        monkeypatch.setattr(parallel, "MIN_PART_ITEMS", 10_000)
        monkeypatch.setattr(laplace, "THREADED_BLOCK_TRIANGLES", 4096)
    V, _, t, _ = bunny_case
    T = t.corners_by_triangle_corner
    g = laplace.triangle_geometry(V, t.triangles)
    plan = laplace.corner_plan(t) if pulled else None
    sums = laplace.vertex_sums(np.ascontiguousarray(V.T), T, ("cotan", "area", "angle", "normal"), area, plan=plan)
    S, W = laplace.cotan_laplacian_terms(V, t.triangles, g)
    assert rel_inf(np.stack(sums["cotan"][0], axis=1), S) < 1e-12 and rel_inf(sums["cotan"][1], W) < 1e-12
    assert rel_inf(sums["area"], laplace.vertex_areas(len(V), t.triangles, g, area)) < 1e-12
    angles = np.bincount(t.triangles.reshape(-1), weights=laplace.corner_angles(g).reshape(-1), minlength=len(V))
    assert rel_inf(sums["angle"], angles) < 1e-12
    face_normals = np.where(g.valid[:, None], g.normal, 0.0)
    normals = np.stack([np.bincount(t.triangles.reshape(-1), weights=np.repeat(face_normals[:, c], 3),
                                    minlength=len(V)) for c in range(3)])
    assert rel_inf(np.stack(sums["normal"]), normals) < 1e-12


def test_pulled_cotan_direction_matches_the_scatter_sums(bunny_case, small_parts, monkeypatch):
    """The iterations' gather kernel (threads, small chunks) against bincount sums S / W."""
    from addon.core import gather

    monkeypatch.setattr(gather, "CHUNK_ROWS", 64)
    V, P, _, _ = bunny_case
    from addon.core import MeshTopology

    t = MeshTopology.from_polygons(len(V), P)  # a fresh plan with the small chunks
    X = np.ascontiguousarray(V.T)
    S, W = laplace.vertex_sums(X, t.corners_by_triangle_corner, ("cotan",))["cotan"]
    S = np.stack(S)
    expected = np.where(W > 0, S / np.where(W > 0, W, 1.0), 0.0)
    pulled = laplace.cotan_direction_pull(X, t, laplace.Workspace())
    assert rel_inf(pulled, expected) < 1e-12
    monkeypatch.setattr(parallel, "THREADS", 1)
    np.testing.assert_array_equal(laplace.cotan_direction_pull(X, t, laplace.Workspace()), pulled)


def test_run_concurrently_returns_in_order_and_raises(monkeypatch):
    monkeypatch.setattr(parallel, "THREADS", 2)
    assert parallel.run_concurrently([lambda: 1, lambda: 2, lambda: 3]) == [1, 2, 3]

    def boom():
        raise ValueError("no")

    with pytest.raises(ValueError, match="no"):
        parallel.run_concurrently([lambda: 1, boom])


def test_work_started_concurrently_may_itself_use_parts(monkeypatch):
    """map_parts inside run_concurrently runs inline: no pool thread waits for the pool."""
    monkeypatch.setattr(parallel, "THREADS", 2)
    inner = lambda: map_parts(lambda p: p * 10, range(4))  # noqa: E731
    assert parallel.run_concurrently([inner, inner, inner]) == [[0, 10, 20, 30]] * 3


def test_a_table_asked_for_by_two_threads_is_built_once(monkeypatch):
    import threading
    import time

    from addon.core import MeshTopology
    from addon.core.primitives import icosphere

    monkeypatch.setattr(parallel, "THREADS", 2)
    V, F = icosphere(2)
    t = MeshTopology.from_triangles(len(V), F)
    builds = []
    lock = threading.Lock()

    def build():
        with lock:
            builds.append(1)
        time.sleep(0.05)
        return object()

    results = parallel.run_concurrently([lambda: t.cached("slow", build)] * 2)
    assert len(builds) == 1 and results[0] is results[1]


def test_parts_run_under_the_callers_errstate(monkeypatch):
    """numpy keeps ``errstate`` per thread and the pool's threads do not inherit it: the parts run
    under the caller's, so what a caller silences (a diverging smoothing's overflow, refused
    afterwards) prints no warnings from the threads, and what it raises on still raises."""
    import warnings

    monkeypatch.setattr(parallel, "THREADS", 2)
    big = np.full(1000, 1e300)

    def overflow(p):
        return float(np.multiply(big, big).max())

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(over="ignore"):
            assert parallel.map_parts(overflow, range(4)) == [np.inf] * 4
            assert parallel.run_concurrently([lambda: overflow(0)] * 2) == [np.inf] * 2
    with np.errstate(over="raise"), pytest.raises(FloatingPointError):
        parallel.map_parts(overflow, range(4))


def test_a_diverging_cotan_smoothing_in_parts_warns_nothing(monkeypatch):
    """Refused with a message, and no RuntimeWarning from the worker threads on the way."""
    import warnings

    from addon.core import MeshTopology, smooth_cotan
    from addon.core.primitives import icosphere

    monkeypatch.setattr(parallel, "THREADS", 2)
    monkeypatch.setattr(parallel, "MIN_PART_ITEMS", 100)
    V, F = icosphere(3)
    t = MeshTopology.from_triangles(len(V), F)
    assert len(parallel.part_slices(t.n_triangles)) > 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="diverged"):
            smooth_cotan(V, t, 200, step=1e3)

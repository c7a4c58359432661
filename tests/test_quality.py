"""Flipped-triangle count between two states of a mesh."""

import numpy as np
import pytest

from addon.core import MeshTopology, count_flipped_triangles
from addon.core.primitives import grid_plane, icosphere
from addon.core.quality import flipped_triangles


def rotation_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_identical_states_have_no_flips():
    V, F = icosphere(2)
    t = MeshTopology.from_triangles(len(V), F)
    assert count_flipped_triangles(V, V, t) == 0
    assert count_flipped_triangles(V, 0.5 * V + 3.0, t) == 0  # scaling/translation keep normals


def test_mirror_flips_every_triangle_of_a_plane():
    V, F = grid_plane(9, 7, jitter=0.2)
    t = MeshTopology.from_triangles(len(V), F)
    # mirroring in x reverses the orientation: every normal (0,0,1) becomes (0,0,-1)
    assert count_flipped_triangles(V, V * np.array([-1.0, 1.0, 1.0]), t) == len(F)
    # a point reflection of a closed sphere keeps every normal: n(−V) = n(V)
    S, G = icosphere(2)
    assert count_flipped_triangles(S, -S, MeshTopology.from_triangles(len(S), G)) == 0


def test_ninety_degree_threshold():
    V, F = grid_plane(6, 6)
    V = V + np.array([0.0, 0.0, 0.0])
    t = MeshTopology.from_triangles(len(V), F)
    tilt = lambda deg: V @ np.array(  # noqa: E731
        [[1, 0, 0], [0, np.cos(np.radians(deg)), -np.sin(np.radians(deg))], [0, np.sin(np.radians(deg)), np.cos(np.radians(deg))]]
    ).T
    assert count_flipped_triangles(V, tilt(89.0), t) == 0
    assert count_flipped_triangles(V, tilt(91.0), t) == len(F)
    assert count_flipped_triangles(V, V @ rotation_z(170).T, t) == 0  # in-plane rotation: normal unchanged


def test_pushing_one_vertex_through_the_plane_flips_only_its_fan():
    V, F = grid_plane(7, 7)
    t = MeshTopology.from_triangles(len(V), F)
    c = 3 * 7 + 3
    W = V.copy()
    # move the center vertex far across a neighbor's opposite edges, in-plane
    W[c, :2] += np.array([2.5, 2.5]) / 6
    flipped = flipped_triangles(V, W, t)
    assert flipped.any()
    assert np.all((F[flipped] == c).any(axis=1))  # only triangles containing the moved vertex


def test_degenerate_states_are_not_counted():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    t = MeshTopology.from_triangles(3, [[0, 1, 2]])
    collapsed = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])
    assert count_flipped_triangles(V, collapsed, t) == 0
    assert count_flipped_triangles(collapsed, V, t) == 0
    empty = MeshTopology.from_triangles(0, np.zeros((0, 3), int))
    assert count_flipped_triangles(np.zeros((0, 3)), np.zeros((0, 3)), empty) == 0


@pytest.mark.parametrize("n", [1, 5])
def test_count_matches_mask(n):
    V, F = icosphere(n % 3 + 1)
    t = MeshTopology.from_triangles(len(V), F)
    rng = np.random.default_rng(n)
    W = V + rng.normal(scale=0.3, size=V.shape)
    mask = flipped_triangles(V, W, t)
    assert mask.dtype == bool and mask.shape == (len(F),)
    assert count_flipped_triangles(V, W, t) == int(mask.sum()) > 0
    # independent check from the triangle normals
    nrm = lambda X: np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])  # noqa: E731
    np.testing.assert_array_equal(mask, np.einsum("ij,ij->i", nrm(V), nrm(W)) < 0)


def test_blocked_check_matches_the_direct_formula():
    """A mesh of several blocks, half of it pushed through: the same triangles as the plain cross product."""
    from addon.core.laplace import BLOCK_TRIANGLES

    V, F = icosphere(5)
    assert len(F) > 2 * BLOCK_TRIANGLES
    t = MeshTopology.from_triangles(len(V), F)
    rng = np.random.default_rng(3)
    W = V + rng.normal(scale=0.02, size=V.shape) * (V[:, 2:] > 0)

    def normals(X):
        return np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])

    expected = np.einsum("ij,ij->i", normals(V), normals(W)) < 0.0
    assert 0 < expected.sum() < len(F)
    np.testing.assert_array_equal(flipped_triangles(V, W, t), expected)


@pytest.mark.parametrize("seed", range(3))
def test_flip_reference_gives_the_same_answers_as_two_states(seed):
    from addon.core.quality import FlipReference

    V, F = grid_plane(40, 30, jitter=0.3)  # 2,262 triangles: several blocks of the kernel
    rng = np.random.default_rng(seed)
    F = F[rng.permutation(len(F))]
    V = V.astype(float)
    V[F[0, 1]] = V[F[0, 0]]  # a triangle degenerate in the reference state
    t = MeshTopology.from_triangles(len(V), F)
    reference = FlipReference(V, t)
    for scale in (0.0, 0.05, 0.3, 1.0):
        W = V + rng.normal(scale=scale, size=V.shape)
        W[F[1, 2]] = 0.5 * (W[F[1, 0]] + W[F[1, 1]])  # and one degenerate in the later state
        expected = flipped_triangles(V, W, t)
        assert scale < 1.0 or expected.sum() > 100  # not only the trivial answer
        np.testing.assert_array_equal(reference.flipped_triangles(W), expected)
        assert reference.count_flipped_triangles(W) == count_flipped_triangles(V, W, t)
    V[0] += 1.0  # the reference keeps its own copy of the positions
    np.testing.assert_array_equal(reference.flipped_triangles(W), expected)


def test_triangle_normals_are_the_geometrys_across_blocks(monkeypatch):
    from addon.core import quality
    from addon.core.laplace import triangle_geometry

    monkeypatch.setattr(quality, "BLOCK_TRIANGLES", 100)  # 320 triangles: four blocks, the last partial
    V, F = icosphere(2)
    V = V + np.random.default_rng(3).normal(0.0, 0.01, V.shape)
    t = MeshTopology.from_triangles(len(V), F)
    normals = quality._triangle_normals(V, t.corners_by_triangle_corner)
    np.testing.assert_array_equal(normals, triangle_geometry(V, t.triangles).normal.T)


@pytest.mark.parametrize("threads", [1, 2])
def test_flip_check_in_parts_gives_the_direct_answer(monkeypatch, threads):
    """Cut into parts of several blocks each (as at 1M triangles), on one thread or two: the same
    triangles as the plain cross product, for two states and against a kept reference."""
    from addon.core import parallel, quality

    monkeypatch.setattr(parallel, "MIN_PART_ITEMS", 5_000)
    monkeypatch.setattr(parallel, "THREADS", threads)
    monkeypatch.setattr(quality, "THREADED_BLOCK_TRIANGLES", 1_000)  # 5,120 per part: the last block partial
    V, F = icosphere(5)  # 20,480 triangles: four parts
    assert len(parallel.part_slices(len(F))) == 4
    t = MeshTopology.from_triangles(len(V), F)
    W = V + np.random.default_rng(5).normal(scale=0.02, size=V.shape) * (V[:, :1] > 0.3)

    def normals(X):
        return np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])

    expected = np.einsum("ij,ij->i", normals(V), normals(W)) < 0.0
    assert 0 < expected.sum() < len(F)
    np.testing.assert_array_equal(flipped_triangles(V, W, t), expected)
    np.testing.assert_array_equal(quality.FlipReference(V, t).flipped_triangles(W), expected)


def test_states_with_another_row_count_are_refused():
    # The gathers clip their indices: three rows short, a count of 2 came back (6 with all rows).
    from addon.core.primitives import icosphere
    from addon.core.quality import FlipReference, count_flipped_triangles

    V, F = icosphere(2)
    t = MeshTopology.from_triangles(len(V), F)
    W = V * [1.0, 1.0, -1.0]
    assert count_flipped_triangles(V, W, t) > 0
    for before, after in ((V, W[:-3]), (V[:-3], W)):
        with pytest.raises(ValueError, match=r"^positions have 159 rows but the topology has 162 vertices$"):
            count_flipped_triangles(before, after, t)
    with pytest.raises(ValueError, match=r"^positions must have shape \(n,3\), not \(162, 2\)$"):
        count_flipped_triangles(V, W[:, :2], t)
    with pytest.raises(ValueError, match="positions have 159 rows but the topology has 162 vertices"):
        FlipReference(V, t).flipped_triangles(W[:-3])
    with pytest.raises(ValueError, match="for a topology of 162 vertices"):  # (the unchecked path: shape only)
        FlipReference(V, t).flipped_triangles_of_result(W[:-3])


def test_non_finite_or_huge_states_are_refused():
    # All-NaN positions counted 0 flips (NaN compares false); at 1e200 the products overflowed.
    from addon.core.primitives import icosphere
    from addon.core.quality import FlipReference

    V, F = icosphere(2)
    t = MeshTopology.from_triangles(len(V), F)
    nan = np.full_like(V, np.nan)
    for before, after in ((V, nan), (nan, V)):
        with pytest.raises(ValueError, match=r"^162 vertices have NaN or infinite coordinates; fix or delete them first$"):
            count_flipped_triangles(before, after, t)
    with pytest.raises(ValueError, match="coordinates up to 1e.200 in magnitude: .* rescale the mesh first"):
        flipped_triangles(V, V * 1e200, t)
    with pytest.raises(ValueError, match="NaN or infinite"):
        FlipReference(V, t).flipped_triangles(nan)
    with pytest.raises(ValueError, match="NaN or infinite"):
        FlipReference(nan, t)


def test_folded_triangles_are_those_against_their_neighbours():
    from addon.core.primitives import grid_plane
    from addon.core.quality import folded_triangles

    V, F = grid_plane(10, 10)
    t = MeshTopology.from_triangles(len(V), F)
    every = np.arange(len(F))
    assert not folded_triangles(V, t, every).any()  # a plane: none
    W = V.copy()
    W[55] += 1.6 * (V[56] - V[55])  # pushed past its neighbor
    folded = folded_triangles(W, t, every)
    normal_z = np.cross(W[F[:, 1]] - W[F[:, 0]], W[F[:, 2]] - W[F[:, 0]])[:, 2]
    np.testing.assert_array_equal(np.flatnonzero(folded), np.flatnonzero(normal_z < 0))  # the two turned over
    assert len(np.flatnonzero(folded)) == 2
    lone = MeshTopology.from_triangles(3, [[0, 1, 2]])
    assert not folded_triangles(np.eye(3), lone, [0]).any()  # nothing to be folded against
    assert folded_triangles(W, t, []).shape == (0,)


def test_new_flips_leave_out_folds_undone_not_folds_of_mixed_winding():
    from addon.core.primitives import grid_plane
    from addon.core.quality import flipped_triangles, folded_triangles, new_flips

    V, F = grid_plane(10, 10)
    t = MeshTopology.from_triangles(len(V), F)
    folded = V.copy()
    folded[55] += 1.6 * (V[56] - V[55])
    assert len(flipped_triangles(folded, V, t).nonzero()[0]) == 2
    assert len(new_flips(folded, V, t)) == 0  # the fold undone: no flip to report
    assert len(new_flips(V, folded, t)) == 2  # the fold made: both
    # Half the grid wound the other way: its seam triangles look folded in every state, so a
    # fold made there must still count (folded before and after; leaving out all that were folded
    # before counted 0 of these 2).
    V, F = grid_plane(11, 11)
    G = np.asarray(F).copy()
    right = V[G].mean(axis=1)[:, 0] > 0.5
    G[right] = G[right][:, ::-1]
    m = MeshTopology.from_triangles(len(V), G)
    assert folded_triangles(V, m, np.arange(len(G))).any()
    W = V.copy()
    W[60] += 1.6 * (V[61] - V[60])  # the seam vertex (0.5, 0.5), pushed past its neighbor along y
    turned = flipped_triangles(V, W, m).nonzero()[0]
    assert len(turned) == 2 and not (~folded_triangles(V, m, turned)).any()
    assert len(new_flips(V, W, m)) == 2


def _patch_flipped(V, inside):
    """``V`` with the vertices ``inside`` (bool) mirrored in x about the patch's center: the triangles
    within turn over together (and agree with each other), its rim folds."""
    W = V.copy()
    centre = V[inside, 0].mean()
    W[inside, 0] = 2 * centre - V[inside, 0]
    return W


def test_a_flipped_patch_smoothed_back_is_no_flip_but_a_patch_flipped_over_is():
    # Enhancement can fold a whole patch; smoothing it back turned every triangle of the patch,
    # whose inner ones agree with each other before: only the rim looked folded, and the inner
    # ones were counted as flips (the user guide's walk: a scan smoothed after enhancing).
    from addon.core.primitives import grid_plane
    from addon.core.quality import flipped_triangles, folded_triangles, new_flips

    V, F = grid_plane(13, 13)
    t = MeshTopology.from_triangles(len(V), F)
    inside = (np.abs(V[:, 0] - 0.5) < 0.3) & (np.abs(V[:, 1] - 0.5) < 0.3)
    patched = _patch_flipped(V, inside)
    turned = flipped_triangles(patched, V, t).nonzero()[0]
    folded = folded_triangles(patched, t, turned)
    assert len(turned) > 30 and 0 < folded.sum() < len(turned)  # inner ones not folded before
    assert len(new_flips(patched, V, t)) == 0  # smoothed back: nothing to warn about
    assert len(new_flips(V, patched, t)) == len(turned)  # flipped over: every one counts
    # A fold undone far from a patch that flipped over at the same time: each group on its own.
    def nearest(x, y):
        return int(np.argmin(np.hypot(V[:, 0] - x, V[:, 1] - y)))

    corner, beside = nearest(1 / 12, 1 / 12), nearest(2 / 12, 1 / 12)
    folded_corner = V.copy()
    folded_corner[corner] += 1.6 * (V[beside] - V[corner])
    assert len(new_flips(folded_corner, V, t)) == 0 and len(new_flips(V, folded_corner, t)) == 2
    assert len(new_flips(folded_corner, patched, t)) == len(turned)  # the patch counts, the corner not


@pytest.mark.parametrize("degrees", [100, 110, 120, 150])
def test_a_region_bent_over_beside_a_fold_it_undid_still_counts(degrees):
    # A review's case: a fold at a hinge undone while half the grid bends over about the hinge
    # by 100-120°: the turned group held the undone fold and nothing looked folded after (a crease
    # under about 130° passes the corner test), so the whole bent half was left out of the count.
    from addon.core.primitives import grid_plane
    from addon.core.quality import creased_triangles, new_flips

    V, F = grid_plane(13, 13)
    t = MeshTopology.from_triangles(len(V), F)

    def nearest(x, y):
        return int(np.argmin(np.hypot(V[:, 0] - x, V[:, 1] - y)))

    hinge, beside = nearest(0.5, 0.5), nearest(5 / 12, 0.5)
    before = V.copy()
    before[hinge] += 1.6 * (V[beside] - V[hinge])
    angle = np.radians(degrees)
    after = V.copy()
    right = V[:, 0] > 0.5 + 1e-9
    d = V[right, 0] - 0.5
    after[right, 0] = 0.5 + d * np.cos(angle)
    after[right, 2] = d * np.sin(angle)
    bent = len(new_flips(V, after, t))
    assert bent > 100
    assert len(new_flips(before, after, t)) >= bent - 4  # (at most the fold's own triangles left out)
    every = np.arange(len(F))
    assert creased_triangles(after, t, every).sum() == 2 * 12  # the two triangles at each hinge edge
    assert not creased_triangles(V, t, every).any()


def test_turned_groups_join_through_shared_edges_only():
    from addon.core.quality import _edge_connected_groups

    T = np.array([[0, 1, 2], [2, 1, 3], [3, 4, 5], [5, 4, 6], [7, 8, 9]]).T  # 0-1 share an edge, 1-2 a vertex
    group, count = _edge_connected_groups(T)
    assert count == 3 and group[0] == group[1] and group[1] != group[2] and group[2] == group[3]
    assert group[4] not in group[:4]
    group, count = _edge_connected_groups(np.zeros((3, 0), dtype=np.int64))
    assert count == 0 and group.shape == (0,)

"""addon.core.fans: the fan walk lists each interior vertex's corners once, in fan order, and the
gather plans built from it list exactly what the sort-based plans list (no bpy)."""

import numpy as np
import pytest

from addon.core import MeshTopology, laplace
from addon.core.fans import fan_walk, vertex_corners
from addon.core.gather import GatherPlan, items_by_owner
from addon.core.primitives import grid_plane, torus
from test_manifold import _fan_meshes


def _quads(F):
    """The grid quads (q00, q10, q11, q01) of :mod:`~addon.core.primitives`' grids, whose
    first half of triangles is (q00, q10, q11) and second half (q00, q11, q01)."""
    half = len(F) // 2
    return np.concatenate((F[:half], F[half:, 2:]), axis=1)


def _meshes():
    yield from _fan_meshes()
    V, F = grid_plane(5, 4)
    yield "quad grid", MeshTopology(len(V), _quads(F).reshape(-1), np.full(len(F) // 2, 4))
    V, F = torus(12, 6)
    yield "quad torus", MeshTopology(len(V), _quads(F).reshape(-1), np.full(len(F) // 2, 4))


MESHES = list(_meshes())
IDS = [name for name, _ in MESHES]


def _uniform_chunks(topology):
    """:func:`laplace.uniform_plan`'s chunks in vertex ids, as a GatherPlan's: ``(d, members, rows)``."""
    plan = laplace.uniform_plan(topology)
    return [(d, plan.order[start:stop], plan.order[rows]) for d, start, stop, rows in plan.chunks]


def _lists(chunks, n):
    """Each owner's items, sorted: a list of n tuples."""
    out = [()] * n
    for d, members, rows in chunks:
        for j, v in enumerate(members.tolist()):
            out[v] = tuple(sorted(rows.reshape(d, len(members))[:, j].tolist()))
    return out


@pytest.mark.parametrize("name, topo", MESHES, ids=IDS)
def test_vertex_corners_count_each_vertex_corners_and_name_one(name, topo):
    # One vertex more than the polygons use: it has no corner.
    topo = MeshTopology(topo.n_vertices + 1, topo.corner_verts, topo.face_sizes)
    count, start = vertex_corners(topo)
    corners_of = [[] for _ in range(topo.n_vertices)]
    for corner, v in enumerate(topo.corner_verts.tolist()):
        corners_of[v].append(corner)
    assert count.tolist() == [len(c) for c in corners_of]
    assert all(s in c for s, c in zip(start.tolist(), corners_of) if c)
    assert start[-1] == -1 and count[-1] == 0
    fan_walk(topo)
    assert not topo.has_table("lapis_fans_vertex_corners")  # the walk used it up


@pytest.mark.parametrize("name, topo", MESHES, ids=IDS)
def test_walk_lists_every_corner_of_a_walked_vertex_once_in_fan_order(name, topo):
    walk = fan_walk(topo)
    cv, nxt = topo.corner_verts, topo.next_corner
    prev = np.empty_like(nxt)
    prev[nxt] = np.arange(len(nxt))
    listed = np.zeros(topo.n_vertices, dtype=bool)
    for members, corners in walk.tables:
        d = corners.shape[0]
        assert (cv[corners] == members).all()
        assert walk.single[members].all() and not listed[members].any()
        listed[members] = True
        degree = np.bincount(cv, minlength=topo.n_vertices)
        assert (degree[members] == d).all()
        assert (np.sort(corners, axis=0)[1:] != np.sort(corners, axis=0)[:-1]).all()  # d distinct corners
        # Fan order: a corner's outgoing edge is the next corner's incoming edge, all the way round.
        assert (cv[nxt[corners]] == cv[prev[np.roll(corners, -1, axis=0)]]).all()
    if name in ("bunny", "closed cone of 100 sides", "quad torus"):
        assert walk.single.all()  # closed manifolds: every vertex has one closed fan
    if name == "closed cone of 100 sides":
        assert not listed[0]  # the apex has more corners than the lockstep walk keeps


@pytest.mark.parametrize("name, topo", MESHES, ids=IDS)
def test_corner_plan_lists_each_vertex_corners(name, topo):
    owners = topo.corners_by_triangle_corner.reshape(-1)
    n = topo.n_vertices
    expected = GatherPlan(np.bincount(owners, minlength=n), items_by_owner(owners, n))
    assert _lists(laplace.corner_plan(topo).chunks, n) == _lists(expected.chunks, n)


@pytest.mark.parametrize("name, topo", MESHES, ids=IDS)
def test_uniform_plan_lists_each_vertex_edge_neighbours(name, topo):
    n = topo.n_vertices
    expected = [set() for _ in range(n)]
    for a, b in topo.edges.tolist():
        expected[a].add(b)
        expected[b].add(a)
    lists = _lists(_uniform_chunks(topo), n)
    assert lists == [tuple(sorted(s)) for s in expected]
    assert [len(x) for x in lists] == topo.valence.tolist()


def test_a_torus_is_walked_whole_and_needs_no_sort_for_its_plans(monkeypatch):
    V, F = torus(20, 10)
    topo = MeshTopology.from_triangles(len(V), F)

    def no_sort(*args, **kwargs):
        raise AssertionError("a closed manifold should need no per-vertex sort")

    monkeypatch.setattr(laplace, "items_by_owner", no_sort)
    monkeypatch.setattr(laplace, "_neighbours_by_vertex", no_sort)
    assert fan_walk(topo).single.all()
    assert sum(len(m) for _, m, _ in laplace.corner_plan(topo).chunks) == len(V)
    assert sum(len(m) for _, m, _ in _uniform_chunks(topo)) == len(V)


@pytest.mark.parametrize("name, topo", [m for m in MESHES if m[0] in ("bunny", "torus with random holes")],
                         ids=["bunny", "holes"])
def test_walk_and_plans_do_not_depend_on_the_parts(name, topo, monkeypatch):
    """Cut into many parts on two threads (as a 1M mesh is): the very same tables."""
    from addon.core import parallel

    def build(t):
        walk = fan_walk(t)
        return walk, laplace.corner_plan(t).chunks, _uniform_chunks(t)

    whole = build(MeshTopology(topo.n_vertices, topo.corner_verts, topo.face_sizes))
    monkeypatch.setattr(parallel, "MIN_PART_ITEMS", 7)
    monkeypatch.setattr(parallel, "THREADS", 2)
    parted_topology = MeshTopology(topo.n_vertices, topo.corner_verts, topo.face_sizes)
    assert len(parallel.part_slices(len(topo.corner_verts))) == parallel.MAX_PARTS
    parted = build(parted_topology)
    np.testing.assert_array_equal(parted[0].single, whole[0].single)
    for (m1, c1), (m2, c2) in zip(parted[0].tables, whole[0].tables, strict=True):
        np.testing.assert_array_equal(m1, m2)
        np.testing.assert_array_equal(c1, c2)
    for p1, p2 in zip(parted[1:], whole[1:]):
        assert len(p1) == len(p2)
        for (d1, m1, r1), (d2, m2, r2) in zip(p1, p2):
            assert d1 == d2
            np.testing.assert_array_equal(m1, m2)
            np.testing.assert_array_equal(r1, r2)

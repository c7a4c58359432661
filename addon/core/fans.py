"""The corners around each vertex, in the order of its fan.

A vertex's *fan* is a set of polygons around it connected through edges at that vertex.
Inside a manifold surface every vertex has exactly one, closed: walking from one of its
corners across an edge into the next polygon, again and again, visits every corner of the
vertex once and comes back. :func:`fan_walk` does that walk for all vertices at once; the
bow-tie check (:mod:`.manifold`) uses which vertices closed, the gather plans
(:mod:`.laplace`) the corners it visited, so both come from one pass.

Pure numpy, no bpy; results are cached with the :class:`~.topology.MeshTopology`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .parallel import map_parts, part_slices

__all__ = ["LOCKSTEP_DEGREES", "FanWalk", "half_edges", "vertex_corners", "fan_walk", "forget_fans"]

#: Vertices with at most this many corners are walked in lockstep, one corner count at a time.
LOCKSTEP_DEGREES = 64


def _cached(topology, key, build):
    return topology.cached("lapis_fans_" + key, build)


def _forget(topology, key):
    """Drop what :func:`_cached` kept under ``key``; whether it was there."""
    return topology.forget_table("lapis_fans_" + key)


def half_edges(topology):
    """Polygon half-edges grouped by undirected edge.

    Returns ``(tail_corner, head_corner, tail_vertex, same_edge_as_next)``, all (h,) and in
    sorted-by-edge order: half-edge ``i`` goes from corner ``tail_corner[i]`` to the next
    corner of its polygon; ``same_edge_as_next[i]`` says half-edge ``i+1`` lies on the same
    undirected edge. Zero-length half-edges (a polygon repeating a vertex) are left out.
    """

    def build():
        keys, corner = topology.half_edges_by_edge
        cv, next_corner = topology.corner_verts, topology.next_corner
        head_corner, tail_vertex = np.empty_like(corner), np.empty_like(corner)
        keep = np.empty(len(corner), dtype=bool)

        def gather(part):  # random reads: twice as fast on two cores
            np.take(next_corner, corner[part], out=head_corner[part])
            np.take(cv, corner[part], out=tail_vertex[part])
            np.not_equal(tail_vertex[part], cv[head_corner[part]], out=keep[part])

        map_parts(gather, part_slices(len(corner)))
        if not keep.all():
            keys, corner, head_corner, tail_vertex = keys[keep], corner[keep], head_corner[keep], tail_vertex[keep]
        same = np.zeros(len(keys), dtype=bool)
        if len(keys) > 1:
            np.equal(keys[1:], keys[:-1], out=same[:-1])
        return corner, head_corner, tail_vertex, same

    return _cached(topology, "half_edges", build)


def vertex_corners(topology):
    """``(count (n,), start (n,))`` int64: how many polygon corners each vertex has, and one of
    them (-1 for a vertex no polygon uses): where :func:`fan_walk` starts.

    Needs no sort, so a new mesh's preparation makes it beside the half-edge sort (on the other
    core); the walk uses it once and drops it.
    """

    def build():
        cv = topology.corner_verts
        n = topology.n_vertices
        start = np.full(n, -1, dtype=np.int64)
        start[cv] = np.arange(len(cv), dtype=np.int64)
        return np.bincount(cv, minlength=n), start

    return _cached(topology, "vertex_corners", build)


def forget_fans(topology):
    """Drop the half-edges and the fan walk (at 1M vertices 207 of the 575 MB a mesh with every
    operator's tables keeps): they serve to build the bow-tie and orientation checks and the
    gather plans, which are kept on their own, and are made again should one still be built.
    Returns whether there was anything to drop."""
    dropped = [_forget(topology, key) for key in ("half_edges", "walk")]
    return any(dropped)


@dataclass
class FanWalk:
    """What :func:`fan_walk` found.

    Attributes:
        single: (n,) bool, the vertex's corners form one closed fan of manifold edges (an
            interior vertex of a manifold surface)
        tables: list of ``(members (k,) int64, corners (d,k) int64)``, one per corner count
            ``d``: ``corners[:, j]`` are the corners of vertex ``members[j]`` in fan order.
            Only single-fan vertices with at most :data:`LOCKSTEP_DEGREES` corners are listed.
    """

    single: np.ndarray
    tables: list


def fan_walk(topology):
    """Walk around every vertex: :class:`FanWalk` (cached with the topology).

    From one corner of each vertex, go "across the outgoing edge, then to the next corner of
    that polygon" while the edge has exactly two polygons traversing it in opposite directions.
    The walk stays at the vertex and visits the corners of one fan; when it closes after as many
    steps as the vertex has corners, that fan is all of them. Vertices where the walk meets
    another kind of edge (boundary, non-manifold, flipped), or closes early (a bow-tie), are not
    ``single``: :mod:`.manifold` looks at them more closely.

    The random gathers and scatters run in :func:`.parallel.part_slices` parts on all cores
    (twice as fast on two); every part writes its own entries, so the result is the same for
    any number of parts or threads.
    """
    return _cached(topology, "walk", lambda: _walk(topology))


def _walk(topology):
    tail_corner, head_corner, tail_vertex, same = half_edges(topology)
    cv = topology.corner_verts
    n, c = topology.n_vertices, len(cv)
    # Edges with exactly two half-edges, traversed in opposite directions: all sequential passes.
    pair = same.copy()
    pair[1:] &= ~same[:-1]
    pair[:-1] &= ~same[1:]
    pair[:-1] &= tail_vertex[:-1] != tail_vertex[1:]
    pair = np.flatnonzero(pair)
    # Across half-edge h, then on to the next corner of the other polygon: that is the head
    # corner of the other half-edge. Corners that cannot go on lead to a sentinel corner c,
    # which leads to itself.
    successor = np.full(c + 1, c, dtype=np.int64)

    def link(part):  # every corner is written once: the parts write disjoint entries
        i = pair[part]
        successor[tail_corner[i]] = head_corner[i + 1]
        successor[tail_corner[i + 1]] = head_corner[i]

    map_parts(link, part_slices(len(pair)))
    degree, start = vertex_corners(topology)
    _forget(topology, "vertex_corners")  # only the walk uses it
    single = np.zeros(n, dtype=bool)
    tables = []
    # Vertices of one corner count d at a time, d steps each, in lockstep: no compaction and no
    # per-vertex bookkeeping. A walk that is back at its start after d steps, and not before,
    # has visited d distinct corners: all of the vertex's, which it keeps in fan order.
    common = (degree > 0) & (degree <= LOCKSTEP_DEGREES)
    for d in np.flatnonzero(np.bincount(degree[common], minlength=1)).tolist():  # (all > 0)
        members = np.flatnonzero(degree == d)
        corners = np.empty((d, len(members)), dtype=np.int64)
        closed = np.empty(len(members), dtype=bool)

        def walk(part, d=d, members=members, corners=corners, closed=closed):
            first = corners[0, part]
            np.take(start, members[part], out=first)
            closed_early = np.zeros(len(first), dtype=bool)
            for step in range(1, d):
                np.take(successor, corners[step - 1, part], out=corners[step, part])
                closed_early |= corners[step, part] == first
            np.equal(successor[corners[d - 1, part]], first, out=closed[part])
            closed[part] &= ~closed_early

        map_parts(walk, part_slices(len(members)))
        single[members] = closed
        tables.append((members, corners) if closed.all() else (members[closed], np.ascontiguousarray(corners[:, closed])))
    # The few vertices with more corners walk together (one walk per distinct degree would
    # cost a Python loop as long as the sum of those degrees); their corners are not kept.
    members = np.flatnonzero(degree > LOCKSTEP_DEGREES)
    if len(members):
        first, d = start[members], degree[members]
        position, returned = first, np.zeros(len(members), dtype=np.int64)
        for step in range(1, int(d.max()) + 1):
            position = successor[position]
            returned[(position == first) & (returned == 0)] = step
        single[members] = returned == d
    return FanWalk(single, tables)

"""Defects real scans have: bow-tie vertices, inconsistent orientation, coincident vertices.

Pure numpy, vectorized (no per-vertex Python loops), no bpy. Everything here
works on a :class:`~.topology.MeshTopology` without changing it; results that
depend only on connectivity are cached in the topology's cache, so repeated
operator calls on the same mesh pay once.

- **Bow-tie (non-manifold) vertex**: the polygons around a vertex form more
  than one *fan* (set of polygons connected through edges at that vertex),
  e.g. two cones touching at their apex. The one-ring is not a disk, so
  curvature is undefined there and smoothing must not move the vertex; Lapis
  treats it exactly like a vertex on a non-manifold edge (:func:`fixed_vertex_mask`).
- **Inconsistent orientation**: an edge with two polygons that traverse it in
  the same direction (one of them is flipped). Unsigned curvature and the
  smoothers do not depend on winding, but signed mean curvature (via vertex
  normals) and the flipped-triangle count do: :func:`inconsistent_edge_count`.
- **Coincident vertices**: a triangle with a zero-length edge. Its corner
  angles are meaningless (``atan2(0, 0) = 0``), so the angle sums at its
  vertices are wrong; their curvature is undefined (:func:`coincident_vertices`).

Fans are first walked (:func:`.fans.fan_walk`), which settles every interior vertex of a
manifold surface; around the others they are found as connected components of polygon
corners: two corners at the same vertex are linked when their polygons share an edge
through that vertex. Components are labeled by hooking and pointer jumping (a few numpy
passes, O(log fan size) rounds).
"""

from __future__ import annotations

import numpy as np

from .fans import fan_walk, half_edges
from .gather import items_by_owner
from .laplace import BLOCK_TRIANGLES, Workspace, _take, check_finite, check_topology
from .topology import MeshTopology

__all__ = [
    "RobustTopology",
    "connected_parts",
    "component_labels",
    "fans_per_vertex",
    "bowtie_vertices",
    "fixed_vertex_mask",
    "inconsistent_edges",
    "inconsistent_edge_count",
    "coincident_triangles",
    "coincident_vertices",
    "robust_curvature",
    "defect_summary",
]

#: An edge shorter than this fraction of its triangle's longest edge counts as zero-length.
COINCIDENT_RELATIVE_LENGTH = 1e-12


def _cached(topology, key, build):
    return check_topology(topology).cached("lapis_manifold_" + key, build)


def connected_parts(topology):
    """The surface's edge-connected parts: ``(part (n,) int64, count)``, parts numbered
    ``0 … count-1`` in the order of their smallest vertex; a vertex no edge uses is a part of its
    own. Kept with the topology (0.16–0.39 s at 1M vertices)."""

    def build():
        edges = topology.edges
        label = component_labels(topology.n_vertices, edges[:, 0], edges[:, 1])
        roots, part = np.unique(label, return_inverse=True)
        return part.reshape(-1).astype(np.int64, copy=False), len(roots)

    return _cached(topology, "parts", build)


def component_labels(n_items, u, w):
    """(n_items,) int64 connected-component label (its smallest member) of each item ``0 …
    n_items-1``, linked by ``u[k] -- w[k]`` (int arrays of one length)."""
    label = np.arange(n_items, dtype=np.int64)
    while len(u):
        lu, lw = label[u], label[w]
        differ = lu != lw
        if not differ.any():
            break
        u, w, lu, lw = u[differ], w[differ], lu[differ], lw[differ]
        # Hook the larger root under the smaller one (labels only ever decrease; when several
        # links hook the same root one of them wins, the others are redone next round)...
        label[np.maximum(lu, lw)] = np.minimum(lu, lw)
        # ...then jump pointers until every item points at its root.
        while True:
            jumped = label[label]
            if np.array_equal(jumped, label):
                break
            label = jumped
    return label


def fans_per_vertex(topology):
    """(n,) int64: number of edge-connected polygon fans around each vertex (0 if unused)."""

    def build():
        single = fan_walk(topology).single  # the common case, found cheaply
        rest = topology.referenced_vertices & ~single
        if not rest.any():
            return single.astype(np.int64)
        # Boundary, non-manifold and inconsistently oriented neighborhoods, and real bow-ties:
        # label the components of the corner graph, restricted to the corners of those vertices.
        return np.where(single, 1, _general_fans(topology, rest))

    return _cached(topology, "fans", build)


def _general_fans(topology, wanted):
    """Fan count by connected components of the corner graph, for the vertices in ``wanted``."""
    with np.errstate(all="ignore"):
        tail_corner, head_corner, tail_vertex, same = half_edges(topology)
        i = np.flatnonzero(same)  # half-edges i and i+1 share an undirected edge
        j = i + 1
        same_direction = tail_vertex[i] == tail_vertex[j]
        # Corner of half-edge j at the tail vertex of i, and at the head vertex of i.
        at_tail = np.where(same_direction, tail_corner[j], head_corner[j])
        at_head = np.where(same_direction, head_corner[j], tail_corner[j])
        cv = topology.corner_verts
        c = len(cv)
        # Number corners vertex by vertex: every link joins corners of one vertex, so the
        # labeling's gathers then stay within a few cache lines (3x faster at 1M vertices).
        rank = np.empty(c, dtype=np.int64)
        by_vertex = items_by_owner(cv, topology.n_vertices)
        rank[by_vertex] = np.arange(c, dtype=np.int64)
        u = np.concatenate((tail_corner[i], head_corner[i]))
        w = np.concatenate((at_tail, at_head))
        keep = wanted[cv[u]]
        u, w = rank[u[keep]], rank[w[keep]]
        label = component_labels(c, u, w)
        roots = cv[by_vertex[label == np.arange(c)]]
        return np.bincount(roots, minlength=topology.n_vertices).astype(np.int64)


def bowtie_vertices(topology):
    """(n,) bool: vertex whose polygons form two or more edge-connected fans."""
    return _cached(topology, "bowtie", lambda: fans_per_vertex(topology) >= 2)


def fixed_vertex_mask(topology):
    """(n,) bool: vertices Lapis never moves and gives no curvature.

    ``topology.fixed_vertices`` (boundary, non-manifold edge, unused) and bow-tie vertices.
    """
    if isinstance(topology, RobustTopology):
        return topology.fixed_vertices
    return _cached(topology, "fixed", lambda: topology.fixed_vertices | bowtie_vertices(topology))


def inconsistent_edges(topology):
    """(e',2) int64: edges with exactly two polygons that traverse them in the same direction."""

    def build():
        tail_corner, head_corner, tail_vertex, same = half_edges(topology)
        cv = topology.corner_verts
        k = len(same)
        # exactly two half-edges on the edge: i and i+1 share it, i-1 and i+2 do not
        prev_same = np.zeros(k, dtype=bool)
        prev_same[1:] = same[:-1]
        next_same = np.zeros(k, dtype=bool)
        next_same[:-1] = same[1:]
        i = np.flatnonzero(same & ~prev_same & ~next_same)
        bad = i[tail_vertex[i] == tail_vertex[i + 1]]
        a, b = cv[tail_corner[bad]], cv[head_corner[bad]]
        return np.stack((np.minimum(a, b), np.maximum(a, b)), axis=1)

    return _cached(topology, "inconsistent", build)


def inconsistent_edge_count(topology):
    """Number of manifold edges whose two polygons disagree on orientation."""
    return len(inconsistent_edges(topology))


def coincident_triangles(V, topology):
    """(m,) bool: triangles with an edge of (relatively) zero length at positions ``V (n,3)``.

    The last answer is kept with the topology: asking again for the same positions (the
    operators' warning, then their curvature) costs one comparison instead of a recount.
    ``ValueError`` for positions :func:`~.laplace.check_finite` refuses (another row count than
    the topology's, NaN or infinite coordinates).
    """
    last = check_topology(topology).recalled("lapis_manifold_coincident")
    if last is not None and last[0].shape == np.shape(V) and np.array_equal(last[0], V):
        return last[1]  # (positions that passed the checks below)
    V = check_finite(V, topology)
    mask = _coincident_triangles(V, topology)
    topology.remember("lapis_manifold_coincident", (V.copy(), mask))
    return mask


def _coincident_triangles(V, topology):
    X = np.ascontiguousarray(V.T)  # (3,n): one row per coordinate
    T = topology.corners_by_triangle_corner  # (3,m)
    m = T.shape[1]
    coincident = np.empty(m, dtype=bool)
    work = Workspace()
    for start in range(0, m, BLOCK_TRIANGLES):  # block by block: the scratch arrays stay in cache
        stop = min(start + BLOCK_TRIANGLES, m)
        size = stop - start
        sq = work.get("sq", (3, size))  # squared lengths of edges 01, 12, 20
        p = work.get("p", (3, size))
        d = work.get("d", (size,))
        sq[...] = 0.0
        for c in range(3):
            for k in range(3):
                _take(X[c], T[k, start:stop], p[k])
            for k in range(3):
                np.subtract(p[(k + 1) % 3], p[k], out=d)
                sq[k] += np.multiply(d, d, out=d)
        limit = np.max(sq, axis=0, out=d)
        limit *= COINCIDENT_RELATIVE_LENGTH ** 2
        np.any(np.less_equal(sq, limit, out=work.get("short", (3, size), bool)), axis=0, out=coincident[start:stop])
    return coincident


def coincident_vertices(V, topology):
    """(n,) bool: vertices of a triangle with a zero-length edge (their angle sums are meaningless)."""
    bad = coincident_triangles(V, topology)
    out = np.zeros(topology.n_vertices, dtype=bool)
    out[topology.triangles[bad].reshape(-1)] = True
    return out


def robust_curvature(V, topology, kind, area="barycentric", signed=False, rounding=None):
    """:func:`~.curvature.curvature_by_kind` with bow-tie vertices undefined too (for ``'MEAN'`` and
    ``'GAUSSIAN'``, which use angles, those of triangles with coincident vertices already are).
    ``rounding``: the positions' relative rounding (:func:`~.curvature.positions_rounding`).

    Returns ``(values (n,) float64, defined (n,) bool)``; undefined values are 0.0.
    """
    from .curvature import curvature_by_kind

    values, defined = curvature_by_kind(V, topology, kind, area=area, signed=signed, rounding=rounding)
    bad = bowtie_vertices(topology)
    if bad.any():
        defined = defined & ~bad
        values = np.where(defined, values, 0.0)
    return values, defined


def defect_summary(V, topology):
    """Counts of every defect Lapis looks at, at positions ``V: (n,3)``: a dict of plain ints
    (``ValueError`` for positions :func:`coincident_triangles` refuses)."""
    coincident = int(coincident_triangles(V, topology).sum())  # (first: it checks V)
    count = topology.edge_face_count
    return {
        "boundary_edges": int((count == 1).sum()),
        "nonmanifold_edges": int((count >= 3).sum()),
        "bowtie_vertices": int(bowtie_vertices(topology).sum()),
        "inconsistent_edges": inconsistent_edge_count(topology),
        "coincident_triangles": coincident,
        "unreferenced_vertices": int((~topology.referenced_vertices).sum()),
        "fixed_vertices": int(fixed_vertex_mask(topology).sum()),
    }


class RobustTopology(MeshTopology):
    """A :class:`~.topology.MeshTopology` whose ``fixed_vertices`` also include bow-tie vertices.

    What the Blender layer builds, so every operator (curvature of each kind,
    both smoothers, enhancement) treats a bow-tie like a vertex on a
    non-manifold edge: never moved, no curvature. Same constructor.
    """

    @property
    def fixed_vertices(self):
        """(n,) bool: the vertices smoothing never moves and curvature leaves undefined: those of
        :class:`~.topology.MeshTopology` (boundary, non-manifold edges, unused) and bow-ties."""
        return _cached(self, "robust_fixed", lambda: MeshTopology.fixed_vertices.fget(self)
                       | bowtie_vertices(self))

    def summary(self):
        out = super().summary()
        out["bowtie_vertices"] = int(bowtie_vertices(self).sum())
        out["inconsistent_edges"] = inconsistent_edge_count(self)
        return out

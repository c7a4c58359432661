"""Mesh quality checks used to warn after aggressive operations."""

from __future__ import annotations

import numpy as np

from .laplace import (BLOCK_TRIANGLES, THREADED_BLOCK_TRIANGLES, Workspace, _cross_products, _dot3, _take,
                      _triangle_geometry_soa, check_finite, check_topology)
from .manifold import component_labels
from .parallel import map_parts, part_slices

__all__ = ["flipped_triangles", "flipped_triangles_of_results", "count_flipped_triangles", "folded_triangles",
           "creased_triangles", "new_flips", "FlipReference"]


def flipped_triangles(V_before, V_after, topology):
    """(m,) bool: triangle normal turned by more than 90° between two states.

    ``V_before, V_after: (n,3) float64`` with the same topology (``ValueError`` for positions
    :func:`~.laplace.check_finite` refuses: another row count, as the gathers do not check their
    indices; NaN, which would compare as no flip). Triangles degenerate in either state are not
    counted. (Several states against one start: :class:`FlipReference` computes the start's
    normals once.)
    """
    V_before = check_finite(V_before, check_topology(topology))
    return flipped_triangles_of_results(V_before, check_finite(V_after, topology), topology)


def flipped_triangles_of_results(V_before, V_after, topology):
    """:func:`flipped_triangles` of two states known to be finite ``(n,3) float64`` (a mesh as
    read and checked, and a smoother's result): only their shapes are checked (the operators
    count the flips of every call: two finiteness passes saved, 4 ms at 1M)."""
    _check_rows(topology, V_before, V_after)
    T = topology.corners_by_triangle_corner
    X0 = np.ascontiguousarray(V_before.T)
    turned = _turned(T, V_after, lambda start, stop, work: _triangle_normals_soa(X0, T[:, start:stop],
                                                                                 work.get_workspace("before")))
    return _without_degenerate(turned, T, V_before, V_after)


def folded_triangles(V, topology, candidates):
    """(k,) bool: which of the triangles ``candidates`` ((k,) int) are folded over at ``V: (n,3)
    float64`` (finite, checked by the caller): the triangle's normal points against the sum of the
    other triangles' normals at two or more of its three corners.

    What tells a fold from a flip that undid one: smoothing a scan turns its folded triangles back
    into line with their neighbors, and :func:`flipped_triangles` counts them too (orientation
    against the start). A triangle alone (no other triangle at its corners) is not folded; nor is
    one of zero area. A triangle wound against its neighbors looks folded, and so can one on a
    ridge sharper than 45°: compare the states before and after (the operators leave a turned
    triangle out of their flip count only when it was folded before and is not after; the core's
    :func:`count_flipped_triangles` counts every turned one). Sums only the triangles at the
    candidates' corners (a mask pass over the corners, then the few).
    """
    candidates = np.asarray(candidates, dtype=np.int64)
    if not len(candidates):
        return np.zeros(0, dtype=bool)
    near, T_near = _triangles_around(topology, candidates)
    return _folded(topology, candidates, near, T_near, _triangle_normals(V, T_near))


def _folded(topology, candidates, near, T_near, normals):
    """:func:`folded_triangles` from the triangles around the candidates (:func:`_triangles_around`,
    or those of a superset of them) and their ``normals (3,k')``."""
    T, n = topology.corners_by_triangle_corner, topology.n_vertices
    corners = T_near.reshape(-1)
    summed = [np.bincount(corners, weights=np.tile(normals[c], 3), minlength=n) for c in range(3)]
    own = normals[:, np.searchsorted(near, candidates)]  # (3,k)
    against = np.zeros(len(candidates), dtype=np.int64)
    for k in range(3):
        v = T[k, candidates]
        dot = sum(own[c] * (summed[c][v] - own[c]) for c in range(3))
        against += dot < 0.0
    return against >= 2


def _triangles_around(topology, candidates):
    """``(near (k',) int64, T_near (3,k'))``: the triangles that share a vertex with one of
    ``candidates`` (ascending; the candidates among them) and their corners: a mask pass over the
    corners, then the few."""
    T = topology.corners_by_triangle_corner
    mark = np.zeros(topology.n_vertices, dtype=bool)
    mark[T[:, candidates].reshape(-1)] = True
    near = np.flatnonzero(mark[T[0]] | mark[T[1]] | mark[T[2]])
    return near, np.ascontiguousarray(T[:, near])


def _edge_neighbours(T):
    """``(first, second)`` (e,) int64: pairs of the triangles of ``T: (3,k)`` (their columns) that
    share an edge, either orientation; an edge of three or more triangles gives the pairs next to
    each other in column order."""
    low, high = np.minimum(T, T[[1, 2, 0]]).reshape(-1), np.maximum(T, T[[1, 2, 0]]).reshape(-1)
    owner = np.tile(np.arange(T.shape[1]), 3)
    order = np.lexsort((owner, high, low))
    low, high, owner = low[order], high[order], owner[order]
    shared = np.flatnonzero((low[1:] == low[:-1]) & (high[1:] == high[:-1]))
    return owner[shared], owner[shared + 1]


def creased_triangles(V, topology, candidates):
    """(k,) bool: which of the triangles ``candidates`` ((k,) int) have an edge across which a
    neighboring triangle's normal points against their own at ``V: (n,3) float64`` (finite,
    checked by the caller): a dihedral angle above 90°, a fold edge. Triangles of zero area
    have no normal to compare and are not creased; on an edge of three or more triangles, the
    triangles are compared in pairs along their order in the mesh."""
    candidates = np.asarray(candidates, dtype=np.int64)
    if not len(candidates):
        return np.zeros(0, dtype=bool)
    near, T_near = _triangles_around(topology, candidates)
    return _creased(candidates, near, T_near, _triangle_normals(V, T_near))


def _creased(candidates, near, T_near, normals):
    """:func:`creased_triangles` from the triangles around the candidates (or a superset of them:
    every triangle on a candidate's edge is among them either way) and their ``normals (3,k')``."""
    first, second = _edge_neighbours(T_near)
    against = np.einsum("ij,ij->j", normals[:, first], normals[:, second]) < 0.0
    creased = np.zeros(len(near), dtype=bool)
    creased[first[against]] = True
    creased[second[against]] = True
    return creased[np.searchsorted(near, candidates)]


def new_flips(V_before, V_after, topology, with_undone=False):
    """(k,) int64 ascending: the triangles flipped from ``V_before`` to ``V_after`` (finite
    ``(n,3) float64`` states, as :func:`flipped_triangles_of_results`) but for the folds undone.
    What the operators count and report. ``with_undone``: ``(flips, u)``, ``u`` how many turned
    triangles were folds undone.

    A fold undone is a group of turned triangles (joined through shared edges) of which some
    were folded before (:func:`folded_triangles`) and none is after, nor has a fold edge after
    (:func:`creased_triangles`, on its inner edges and its rim): smoothing a scan turns its
    folds back into line, and smoothing an enhanced mesh turns a whole flipped patch back, whose
    inner triangles agree with each other before (only its rim looks folded). A group that
    turned with no fold before (a patch flipped over), or is folded or creased after (a region
    bent over beside the fold it undid), counts whole.
    """
    turned = np.flatnonzero(flipped_triangles_of_results(V_before, V_after, topology))
    if not len(turned):
        return (turned, 0) if with_undone else turned
    # The triangles around the turned ones, found once for the three checks below.
    near, T_near = _triangles_around(topology, turned)
    folded_before = _folded(topology, turned, near, T_near, _triangle_normals(V_before, T_near))
    if not folded_before.any():
        return (turned, 0) if with_undone else turned
    group, count = _edge_connected_groups(topology.corners_by_triangle_corner[:, turned])
    undone = np.zeros(count, dtype=bool)
    undone[group[folded_before]] = True
    normals_after = _triangle_normals(V_after, T_near)
    undone[group[_folded(topology, turned, near, T_near, normals_after)]] = False
    maybe = np.flatnonzero(undone[group])  # (the turned triangles of groups still undone)
    if len(maybe):
        undone[group[maybe[_creased(turned[maybe], near, T_near, normals_after)]]] = False
    flips = turned[~undone[group]]
    return (flips, len(turned) - len(flips)) if with_undone else flips


def _edge_connected_groups(T):
    """``(group (k,) int64, count)``: the triangles of ``T: (3,k)`` joined through shared edges
    (either orientation), groups numbered ``0 … count-1``."""
    first, second = _edge_neighbours(T)
    label = component_labels(T.shape[1], first, second)
    roots, group = np.unique(label, return_inverse=True)
    return group.reshape(-1).astype(np.int64, copy=False), len(roots)


def _check_rows(topology, *states):
    """``ValueError`` unless every state has ``(n_vertices, 3)`` rows (only the shape: for the
    smoothers' own results, which are finite, where a finiteness pass would cost 5 ms per state at
    1M in every repair iteration; what a caller passes goes through :func:`~.laplace.check_finite`)."""
    for V in states:
        shape = np.shape(V)
        if len(shape) != 2 or shape[1] != 3 or shape[0] != topology.n_vertices:
            raise ValueError(f"positions of shape {shape} for a topology of {topology.n_vertices:,} vertices: "
                             f"they must be ({topology.n_vertices:,}, 3)")


def _turned(T, V_after, normals_before):
    """(m,) bool: the normal at ``V_after`` points away from the one before (negative dot
    product), block by block so the scratch arrays stay in cache, on all cores (0.096 -> 0.07-0.08 s
    at 2M triangles on two). ``normals_before(start, stop, work)``: the ``(3, stop - start)``
    normals of triangles ``start:stop`` before (``work``: the calling thread's workspace)."""
    X1 = np.ascontiguousarray(np.asarray(V_after, dtype=np.float64).T)
    m = T.shape[1]
    turned = np.empty(m, dtype=bool)
    parts = part_slices(m)
    block = BLOCK_TRIANGLES if len(parts) == 1 else THREADED_BLOCK_TRIANGLES

    def run(part):
        work = Workspace()
        for start in range(part.start, part.stop, block):
            stop = min(start + block, part.stop)
            n0 = normals_before(start, stop, work)
            n1 = _triangle_normals_soa(X1, T[:, start:stop], work)
            cosine = work.get("cosine", (stop - start,))
            np.less(_dot3(n0, n1, cosine, work.get("tmp", (stop - start,))), 0.0, out=turned[start:stop])

    map_parts(run, parts)
    return turned


def _without_degenerate(turned, T, V_before, V_after):
    """``turned`` with the triangles degenerate in either state cleared (in place)."""
    candidates = np.flatnonzero(turned)
    if len(candidates):
        # The degeneracy test needs the full geometry: only for the (few) turned triangles.
        sub = np.ascontiguousarray(T[:, candidates])
        valid = [_triangle_geometry_soa(np.ascontiguousarray(np.asarray(V, dtype=np.float64).T), sub, Workspace()).valid
                 for V in (V_before, V_after)]
        turned[candidates] = valid[0] & valid[1]
    return turned


class FlipReference:
    """The triangle normals of one state ``V: (n,3) float64``, to count flips of later states against it.

    :func:`flipped_triangles` computes both states' normals each time; a loop that compares
    state after state with the same start (the repair iterations of
    :func:`~.enhancement.enhance_and_repair`) reads the start's from here instead, at
    ``3 m`` float64 kept (48 MB at 2M triangles). The same answers as :func:`flipped_triangles`.
    """

    def __init__(self, V, topology):
        self.V = np.array(check_finite(V, check_topology(topology)), copy=True)
        self.topology = topology
        self.normals = _triangle_normals(self.V, topology.corners_by_triangle_corner)

    def flipped_triangles(self, V_after):
        """(m,) bool: triangle normal turned by more than 90° from the reference state to ``V_after``
        (``ValueError`` for positions :func:`~.laplace.check_finite` refuses)."""
        return self.flipped_triangles_of_result(check_finite(V_after, self.topology))

    def flipped_triangles_of_result(self, V_after):
        """:meth:`flipped_triangles` of the smoothers' own (finite) result ``V_after (n,3) float64``:
        only its shape is checked (a loop of repair iterations calls it at every iteration)."""
        _check_rows(self.topology, V_after)
        T = self.topology.corners_by_triangle_corner
        turned = _turned(T, V_after, lambda start, stop, work: self.normals[:, start:stop])
        return _without_degenerate(turned, T, self.V, V_after)

    def count_flipped_triangles(self, V_after):
        """Number of triangles whose normal turned by more than 90° from the reference state."""
        return int(self.flipped_triangles(V_after).sum())


def _triangle_normals_soa(X, T, work):
    """(3,m) ``(p1-p0) × (p2-p0)`` from ``X: (3,n)`` and ``T: (3,m)``, in ``work``'s arrays."""
    m = T.shape[1]
    p = work.get("corner", (3, m))
    a = work.get("a", (3, m))
    b = work.get("b", (3, m))
    for c in range(3):
        for k in range(3):
            _take(X[c], T[k], p[k])
        np.subtract(p[1], p[0], out=a[c])
        np.subtract(p[2], p[0], out=b[c])
    return _cross_products(a, b, work.get("normal", (3, m)), p[0])


def _triangle_normals(V, T):
    """(3,m) unnormalized normals ``(p1-p0) × (p2-p0)`` of corners ``T: (3,m)`` at ``V: (n,3)``.

    The same numbers as :attr:`TriangleGeometry.normal`, without the rest of the geometry;
    block by block, so the scratch arrays stay in cache.
    """
    X = np.ascontiguousarray(np.asarray(V, dtype=np.float64).T)
    T = np.asarray(T)
    m = T.shape[1]
    normals = np.empty((3, m))
    work = Workspace()
    for start in range(0, m, BLOCK_TRIANGLES):
        stop = min(start + BLOCK_TRIANGLES, m)
        normals[:, start:stop] = _triangle_normals_soa(X, T[:, start:stop], work)
    return normals


def count_flipped_triangles(V_before, V_after, topology):
    """Number of triangles whose normal turned by more than 90° (:func:`flipped_triangles`;
    ``V_before, V_after: (n,3)``)."""
    return int(flipped_triangles(V_before, V_after, topology).sum())

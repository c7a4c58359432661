"""Cotan weights per edge, and Laplace–Beltrami smoothing with negative weights clamped (opt-in).

The reference (SPEC 1.2, 2.2) uses ``w_ij = cot α_ij + cot β_ij`` as it is.
Where the two angles opposite an edge add up to more than 180° (obtuse or
sliver triangles) ``w_ij < 0``: the vertex is pulled *away* from that
neighbor. ``clamp=True`` replaces each edge weight by ``max(w_ij, 0)``
(the whole edge weight, not each cotangent), which makes every step a convex
combination of the neighbors where the weight sum is positive. Default off:
the exact specification. ``docs/robustness.md`` has the measurements.

Same conventions as :mod:`.smoothing`: Jacobi iterations, weights recomputed
from the current geometry every iteration, fixed vertices never move.
Edges here are the triangulation's (a quad's diagonal carries a cotan weight
like any other edge), as in :mod:`.laplace`.
"""

from __future__ import annotations

import numpy as np

from .laplace import _triangle_geometry_soa, check_finite, check_topology, geometry_of
from .smoothing import _iterate, smooth

__all__ = ["triangle_edges", "cotan_edge_weights", "negative_weight_edges", "smooth_cotan_clamped",
           "smooth_clamped"]


def triangle_edges(topology):
    """``(edges (E,2) int64, edge_of (3,m) int64)``: unique triangulation edges; ``edge_of[k, t]`` is
    the edge opposite corner ``k`` of triangle ``t``. Cached in the topology."""
    def build():
        T = topology.corners_by_triangle_corner  # (3,m)
        a = np.concatenate((T[1], T[2], T[0]))  # edge opposite corner k joins corners k+1, k+2
        b = np.concatenate((T[2], T[0], T[1]))
        n = np.int64(max(topology.n_vertices, 1))
        keys = np.minimum(a, b) * n + np.maximum(a, b)
        unique, inverse = np.unique(keys, return_inverse=True)
        edges = np.stack((unique // n, unique % n), axis=1)
        return edges, inverse.reshape(3, -1)

    return check_topology(topology).cached("lapis_clamped_triangle_edges", build)


def _edge_weights(geometry, topology):
    edges, edge_of = triangle_edges(topology)
    cot = geometry.cot.T  # (3,m) cotangent at corner k = weight term of the opposite edge
    return edges, np.bincount(edge_of.reshape(-1), weights=np.ascontiguousarray(cot).reshape(-1),
                              minlength=len(edges))


def cotan_edge_weights(V, topology):
    """``(edges (E,2) int64, w (E,) float64)``: ``w_ij = cot α_ij + cot β_ij`` (dimensionless) over
    the triangulation's edges at ``V: (n,3)`` (one term on a boundary edge; degenerate triangles
    contribute 0). ``ValueError`` for positions :func:`~.laplace.check_finite` refuses (another
    row count than the topology's, NaN or infinite coordinates)."""
    V = check_finite(V, topology)
    return _edge_weights(geometry_of(np.ascontiguousarray(V.T), topology), topology)


def negative_weight_edges(V, topology):
    """Number of edges with a negative cotan weight at positions ``V: (n,3)`` (checked as by
    :func:`cotan_edge_weights`)."""
    return int((cotan_edge_weights(V, topology)[1] < 0.0).sum())


def _clamped_direction_soa(X, topology, work):
    """``Σ w⁺_ij (x_j - x_i) / Σ w⁺_ij`` as (3,n), ``w⁺ = max(w, 0)``; 0 where the sum is 0."""
    T = topology.corners_by_triangle_corner
    g = _triangle_geometry_soa(X, T, work)
    edges, w = _edge_weights(g, topology)
    np.maximum(w, 0.0, out=w)
    i, j = edges[:, 0], edges[:, 1]
    n = X.shape[1]
    W = np.bincount(i, weights=w, minlength=n) + np.bincount(j, weights=w, minlength=n)
    ok = W > 0.0
    L = work.get("clamped_direction", X.shape)
    L.fill(0.0)
    for c in range(3):
        d = w * (X[c][j] - X[c][i])
        S = np.bincount(i, weights=d, minlength=n) - np.bincount(j, weights=d, minlength=n)
        np.divide(S, W, out=L[c], where=ok)
    return L


def smooth_cotan_clamped(V, topology, iterations=10, step=0.5, weights=None, progress=None):
    """Laplace–Beltrami smoothing with each edge weight clamped to ``max(w_ij, 0)``.

    Identical to :func:`~.smoothing.smooth_cotan` on meshes without negative
    weights (up to rounding: the sums are taken per edge instead of per corner).
    """

    def direction_of(X, work):
        return _clamped_direction_soa(X, topology, work)

    return _iterate(V, topology, iterations, step, weights, progress, direction_of)


def smooth_clamped(V, topology, method="UNIFORM", iterations=10, step=0.5, weights=None, progress=None,
                   clamp_weights=False):
    """:func:`~.smoothing.smooth` with ``clamp_weights`` for ``'COTAN'`` (uniform weights are never negative)."""
    if clamp_weights and method == "COTAN":
        return smooth_cotan_clamped(V, topology, iterations, step, weights, progress)
    return smooth(V, topology, method, iterations, step, weights, progress)


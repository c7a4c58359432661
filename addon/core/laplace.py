"""Discrete Laplacians: uniform (graph) and Laplace–Beltrami (cotan).

All positions are ``V: (n,3) float64``; results are per vertex and come with
``defined: (n,) bool`` telling where the value means something.

Sign convention: both Laplacians point from a vertex towards the average of
its neighbours, so on a convex surface they point *inwards* (against the
outward normal). On a sphere of radius r, ``L_B ≈ -(2/r) n``.

Degenerate triangles (area ≤ 1e-12 × longest edge², i.e. zero-area and
collinear triangles, at any scale) contribute nothing to cotan weights and
areas. A vertex whose area is zero or whose cotan weight sum is not positive
is not *defined*: its Laplacian is reported as zero.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "AREA_KINDS",
    "TriangleGeometry",
    "triangle_geometry",
    "vertex_areas",
    "uniform_laplacian",
    "cotan_laplacian_terms",
    "laplace_beltrami",
]

AREA_KINDS = ("barycentric", "voronoi")

#: Relative threshold below which a triangle counts as degenerate.
DEGENERATE_RELATIVE_AREA = 1e-12


def check_finite(V):
    """Raise ``ValueError`` naming how many vertices have NaN or infinite coordinates."""
    V = np.asarray(V)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"positions must have shape (n,3), not {V.shape}")
    bad = ~np.isfinite(V).all(axis=1)
    count = int(bad.sum())
    if count:
        raise ValueError(
            f"{count:,} {'vertices' if count != 1 else 'vertex'} "
            f"{'have' if count != 1 else 'has'} NaN or infinite coordinates; "
            "fix or delete them first"
        )
    return np.ascontiguousarray(V, dtype=np.float64)


def scatter_add(index, values, n):
    """Sum ``values`` rows into ``n`` bins. ``index: (k,)``, ``values: (k,)`` or ``(k,d)``."""
    if values.ndim == 1:
        return np.bincount(index, weights=values, minlength=n)
    out = np.empty((n, values.shape[1]), dtype=np.float64)
    for c in range(values.shape[1]):
        out[:, c] = np.bincount(index, weights=values[:, c], minlength=n)
    return out


class TriangleGeometry:
    """Per-triangle quantities of one geometric state.

    Attributes:
        double_area: (m,) float64, twice the triangle area (``|e1 × e2|``)
        cot: (m,3) float64, cotangent of the angle at each corner (0 on degenerate triangles)
        sq_len: (m,3) float64, squared length of the edge opposite each corner
        valid: (m,) bool, False for degenerate triangles
        normal: (m,3) float64, unnormalised normal ``(p1-p0) × (p2-p0)``
        dot: (m,3) float64, dot product of the two edge vectors at each corner
    """

    __slots__ = ("double_area", "cot", "sq_len", "valid", "normal", "dot")


def triangle_geometry(V, triangles):
    """Edge vectors, areas and corner cotangents of ``triangles: (m,3)`` at ``V: (n,3)``."""
    p0 = V[triangles[:, 0]]
    p1 = V[triangles[:, 1]]
    p2 = V[triangles[:, 2]]
    # e_k is the edge opposite corner k.
    e0 = p2 - p1
    e1 = p0 - p2
    e2 = p1 - p0
    normal = np.cross(e2, -e1)
    double_area = np.sqrt(np.einsum("ij,ij->i", normal, normal))
    sq_len = np.stack(
        (np.einsum("ij,ij->i", e0, e0), np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e2, e2)),
        axis=1,
    )
    # The angle at corner k is between edges e_{k+1} and -e_{k+2}.
    dot = -np.stack(
        (np.einsum("ij,ij->i", e1, e2), np.einsum("ij,ij->i", e2, e0), np.einsum("ij,ij->i", e0, e1)),
        axis=1,
    )
    valid = double_area > 2.0 * DEGENERATE_RELATIVE_AREA * sq_len.max(axis=1)
    safe = np.where(valid, double_area, 1.0)
    cot = np.where(valid[:, None], dot / safe[:, None], 0.0)
    g = TriangleGeometry()
    g.double_area = np.where(valid, double_area, 0.0)
    g.cot = cot
    g.sq_len = sq_len
    g.valid = valid
    g.normal = normal
    g.dot = dot
    return g


def corner_angles(geometry):
    """(m,3) float64 interior angle at each corner, in radians, from ``atan2(|cross|, dot)``.

    Degenerate triangles keep their limiting angles (e.g. 0, 0, π for a
    collinear triangle), so angle sums around a vertex stay consistent.
    """
    g = geometry
    area2 = np.sqrt(np.einsum("ij,ij->i", g.normal, g.normal))
    return np.arctan2(area2[:, None], g.dot)


def vertex_areas(n, triangles, geometry, area="barycentric"):
    """Per-vertex area ``A(v)``: (n,) float64, in squared length units.

    ``'barycentric'``: one third of the incident triangle areas (the reference).
    ``'voronoi'``: mixed Voronoi area of Meyer, Desbrun, Schröder and Barr
    (2003): the Voronoi region for non-obtuse triangles, and for an obtuse
    triangle half its area at the obtuse corner and a quarter at the others.
    Both partition the total surface area.
    """
    g = geometry
    tri_area = 0.5 * g.double_area
    if area == "barycentric":
        per_corner = np.repeat((tri_area / 3.0)[:, None], 3, axis=1)
    elif area == "voronoi":
        cot, sq = g.cot, g.sq_len
        # Voronoi part at corner k: (|e_{k+1}|² cot_{k+1} + |e_{k+2}|² cot_{k+2}) / 8.
        voronoi = np.stack(
            (
                sq[:, 1] * cot[:, 1] + sq[:, 2] * cot[:, 2],
                sq[:, 2] * cot[:, 2] + sq[:, 0] * cot[:, 0],
                sq[:, 0] * cot[:, 0] + sq[:, 1] * cot[:, 1],
            ),
            axis=1,
        ) / 8.0
        obtuse_corner = g.dot < 0.0
        obtuse = obtuse_corner.any(axis=1)
        fallback = np.where(obtuse_corner, 0.5, 0.25) * tri_area[:, None]
        per_corner = np.where(obtuse[:, None], fallback, voronoi)
    else:
        raise ValueError(f"area must be one of {AREA_KINDS}, not {area!r}")
    per_corner = np.where(g.valid[:, None], per_corner, 0.0)
    return scatter_add(triangles.reshape(-1), per_corner.reshape(-1), n)


def uniform_laplacian(V, topology):
    """Uniform Laplacian ``L_U(v) = (1/N) Σ_i (x_i - x)`` over polygon-edge neighbours.

    Returns ``(L (n,3) float64, defined (n,) bool)``; vertices without
    neighbours are undefined and get ``L = 0``.
    """
    n = topology.n_vertices
    e = topology.edges
    valence = topology.valence
    neighbour_sum = scatter_add(
        np.concatenate((e[:, 0], e[:, 1])), np.concatenate((V[e[:, 1]], V[e[:, 0]])), n
    )
    defined = valence > 0
    L = np.zeros((n, 3))
    L[defined] = neighbour_sum[defined] / valence[defined, None] - V[defined]
    return L, defined


def cotan_laplacian_terms(V, triangles, geometry):
    """Unnormalised cotan sums per vertex.

    Returns ``(S (n,3), W (n,))`` with ``S(v) = Σ_i w_i (x_i - x)`` and
    ``W(v) = Σ_i w_i``, where ``w_i = cot α_i + cot β_i`` (one term on a
    boundary edge, all terms on a non-manifold edge).
    """
    n = len(V)
    cot = geometry.cot
    T = triangles
    # Vertex at corner k receives cot_{k+2} (x_{k+1} - x) + cot_{k+1} (x_{k+2} - x).
    weighted = np.empty((len(T), 3, 3))
    weight_sum = np.empty((len(T), 3))
    for k in range(3):
        k1, k2 = (k + 1) % 3, (k + 2) % 3
        c1 = cot[:, k2]  # weight of edge (k, k+1): cot of the angle opposite it
        c2 = cot[:, k1]  # weight of edge (k, k+2)
        x = V[T[:, k]]
        weighted[:, k, :] = c1[:, None] * (V[T[:, k1]] - x) + c2[:, None] * (V[T[:, k2]] - x)
        weight_sum[:, k] = c1 + c2
    index = T.reshape(-1)
    S = scatter_add(index, weighted.reshape(-1, 3), n)
    W = scatter_add(index, weight_sum.reshape(-1), n)
    return S, W


def laplace_beltrami(V, topology, area="barycentric", geometry=None):
    """Laplace–Beltrami operator ``L_B(v) = (1/2A) Σ_i w_i (x_i - x)``.

    ``V: (n,3) float64``. ``area`` is ``'barycentric'`` (reference) or
    ``'voronoi'``. Returns ``(L (n,3) float64, A (n,) float64, defined (n,) bool)``.
    Undefined (L = 0): fixed vertices (boundary, non-manifold, unused) and
    vertices with zero area.
    """
    T = topology.triangles
    g = geometry if geometry is not None else triangle_geometry(V, T)
    A = vertex_areas(len(V), T, g, area)
    S, _ = cotan_laplacian_terms(V, T, g)
    defined = (A > 0.0) & ~topology.fixed_vertices
    L = np.zeros_like(V)
    L[defined] = S[defined] / (2.0 * A[defined, None])
    return L, A, defined

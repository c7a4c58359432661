"""Mesh quality checks used to warn after aggressive operations."""

from __future__ import annotations

import numpy as np

from .laplace import triangle_geometry

__all__ = ["flipped_triangles", "count_flipped_triangles", "triangle_normals"]


def flipped_triangles(V_before, V_after, topology):
    """(m,) bool: triangle normal turned by more than 90° between two states.

    ``V_before, V_after: (n,3) float64`` with the same topology. Triangles
    degenerate in either state are not counted.
    """
    T = topology.corners_by_triangle_corner
    n0 = triangle_normals(V_before, T)
    n1 = triangle_normals(V_after, T)
    turned = np.einsum("ij,ij->j", n0, n1) < 0.0
    candidates = np.flatnonzero(turned)
    if len(candidates):
        # The degeneracy test needs the full geometry: only for the (few) turned triangles.
        sub = T[:, candidates].T
        turned[candidates] = triangle_geometry(V_before, sub).valid & triangle_geometry(V_after, sub).valid
    return turned


def triangle_normals(V, T):
    """(3,m) unnormalised normals ``(p1-p0) × (p2-p0)`` of corners ``T: (3,m)`` at ``V: (n,3)``.

    The same numbers as :attr:`TriangleGeometry.normal`, without the rest of the geometry.
    """
    X = np.ascontiguousarray(np.asarray(V, dtype=np.float64).T)
    p0, p1, p2 = (X[:, T[k]] for k in range(3))  # (3 coordinates, m) each
    a = p1 - p0
    b = p2 - p0
    return np.stack((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]))


def count_flipped_triangles(V_before, V_after, topology):
    """Number of triangles whose normal turned by more than 90°."""
    return int(flipped_triangles(V_before, V_after, topology).sum())

"""Mesh quality checks used to warn after aggressive operations."""

from __future__ import annotations

import numpy as np

from .laplace import triangle_geometry

__all__ = ["flipped_triangles", "count_flipped_triangles"]


def flipped_triangles(V_before, V_after, topology):
    """(m,) bool: triangle normal turned by more than 90° between two states.

    ``V_before, V_after: (n,3) float64`` with the same topology. Triangles
    degenerate in either state are not counted.
    """
    T = topology.corners_by_triangle_corner.T  # (m,3) view of the cached (3,m) array: no copy
    g0 = triangle_geometry(V_before, T)
    g1 = triangle_geometry(V_after, T)
    turned = np.einsum("ij,ij->i", g0.normal, g1.normal) < 0.0
    return turned & g0.valid & g1.valid


def count_flipped_triangles(V_before, V_after, topology):
    """Number of triangles whose normal turned by more than 90°."""
    return int(flipped_triangles(V_before, V_after, topology).sum())

"""Meshes with known analytic curvature, for tests, benchmarks and demos.

Each returns ``(V (n,3) float64, F (m,3) int64)`` with counter-clockwise
winding seen from outside (outward normals).
"""

from __future__ import annotations

import numpy as np

__all__ = ["icosphere", "torus", "torus_curvature", "grid_plane", "uv_sphere"]


def icosphere(subdivisions=3, radius=1.0):
    """Icosahedron subdivided ``subdivisions`` times, projected onto the sphere.

    ``10 * 4**s + 2`` vertices. Analytic ``H = 1/r``, ``K = 1/r²``.
    """
    t = (1.0 + 5.0 ** 0.5) / 2.0
    V = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )
    F = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(int(subdivisions)):
        edges = np.sort(np.concatenate((F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]])), axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        mid = V[unique[:, 0]] + V[unique[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(F)
        a, b, c = (inverse[:m] + len(V)), (inverse[m:2 * m] + len(V)), (inverse[2 * m:] + len(V))
        V = np.concatenate((V, mid))
        F = np.concatenate(
            (np.stack((F[:, 0], a, c), 1), np.stack((F[:, 1], b, a), 1),
             np.stack((F[:, 2], c, b), 1), np.stack((a, b, c), 1))
        )
    return V * radius, F


def torus(major_segments=512, minor_segments=128, major_radius=2.0, minor_radius=0.5):
    """Torus ``((R + r cos v) cos u, (R + r cos v) sin u, r sin v)`` on a regular grid.

    Each grid quad is split along one diagonal. Use :func:`torus_curvature`
    for the analytic values.
    """
    u = np.arange(major_segments) * (2.0 * np.pi / major_segments)
    v = np.arange(minor_segments) * (2.0 * np.pi / minor_segments)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = major_radius + minor_radius * np.cos(vv)
    V = np.stack((ring * np.cos(uu), ring * np.sin(uu), minor_radius * np.sin(vv)), axis=-1)
    i, j = np.meshgrid(np.arange(major_segments), np.arange(minor_segments), indexing="ij")
    i1 = (i + 1) % major_segments
    j1 = (j + 1) % minor_segments
    idx = lambda a, b: (a * minor_segments + b).reshape(-1)  # noqa: E731
    q00, q10, q11, q01 = idx(i, j), idx(i1, j), idx(i1, j1), idx(i, j1)
    F = np.concatenate((np.stack((q00, q10, q11), 1), np.stack((q00, q11, q01), 1)))
    return V.reshape(-1, 3), F.astype(np.int64)


def torus_curvature(V, major_radius=2.0, minor_radius=0.5):
    """Analytic ``(H, K)`` of the torus at points ``V`` (outward normal, H > 0 outside)."""
    R, r = major_radius, minor_radius
    rho = np.hypot(V[:, 0], V[:, 1])
    cos_v = np.clip((rho - R) / r, -1.0, 1.0)
    H = (R + 2.0 * r * cos_v) / (2.0 * r * (R + r * cos_v))
    K = cos_v / (r * (R + r * cos_v))
    return H, K


def grid_plane(nx=32, ny=32, jitter=0.0, seed=0, size=1.0):
    """Flat square in z = 0 triangulated on a grid; ``jitter`` moves interior points in-plane.

    ``jitter`` is a fraction of the grid spacing, per coordinate. Below 0.25
    every triangle keeps its orientation (each vertex moves less than
    ``0.25 √2 h``, so a corner and its opposite edge close in by less than
    ``h/√2``, the smallest altitude); from about 0.3 on, triangles can fold over.
    """
    x, y = np.meshgrid(np.linspace(0, size, nx), np.linspace(0, size, ny), indexing="ij")
    V = np.stack((x, y, np.zeros_like(x)), -1).reshape(-1, 3)
    if jitter:
        rng = np.random.default_rng(seed)
        interior = ((x > 0) & (x < size) & (y > 0) & (y < size)).reshape(-1)
        h = size / (max(nx, ny) - 1)
        V[interior, :2] += rng.uniform(-jitter, jitter, (interior.sum(), 2)) * h
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    idx = lambda a, b: (a * ny + b).reshape(-1)  # noqa: E731
    q00, q10, q11, q01 = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
    F = np.concatenate((np.stack((q00, q10, q11), 1), np.stack((q00, q11, q01), 1)))
    return V, F.astype(np.int64)


def uv_sphere(segments=64, rings=32, radius=1.0):
    """Latitude–longitude sphere with triangle fans at the poles."""
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.arange(segments) * (2.0 * np.pi / segments)
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    body = np.stack((np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)), -1).reshape(-1, 3)
    V = np.concatenate(([[0, 0, 1]], body, [[0, 0, -1]])) * radius
    south = len(V) - 1
    ring = lambda k, s: 1 + k * segments + (s % segments)  # noqa: E731
    s = np.arange(segments)
    F = [np.stack((np.zeros(segments, int), ring(0, s), ring(0, s + 1)), 1)]
    for k in range(rings - 2):
        a, b, c, d = ring(k, s), ring(k + 1, s), ring(k + 1, s + 1), ring(k, s + 1)
        F += [np.stack((a, b, c), 1), np.stack((a, c, d), 1)]
    F.append(np.stack((ring(rings - 2, s + 1), ring(rings - 2, s), np.full(segments, south)), 1))
    return V, np.concatenate(F).astype(np.int64)

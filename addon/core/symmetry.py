"""Mirror partners of vertices across a coordinate plane, found by position as Blender's X Mirror finds them.

Blender's Edit-Mode tools with Mesh Symmetry X (``Mesh.use_mirror_x``) move, with each
selected vertex, the unselected vertex at its mirror image: the vertex nearest to the image
``(-x, y, z)``, if it lies within :data:`MIRROR_TOLERANCE` and is not the vertex itself (one on
the mirror plane has no partner). Pure numpy, no bpy.
"""

from __future__ import annotations

import operator

import numpy as np

from .topology import _index_array

__all__ = ["MIRROR_TOLERANCE", "mirror_partners"]

#: Blender's distance for a mirror partner (its ``KD_THRESH``), in the mesh's own units.
MIRROR_TOLERANCE = 2e-5

#: Candidate pairs examined at once: bounds the memory of a dense cluster (about 0.3 GB).
_PAIRS_PER_CHUNK = 1 << 23
_CORNERS = np.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)])
# Odd 64-bit multipliers of the cell hash (splitmix64's and xxhash's), and splitmix64's finalizer.
_HASH = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)
_MIX = (np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))
#: Cell indices at most this large: a vertex farther out (beyond about 4.5e10 at Blender's
#: tolerance, where float32 positions are thousands of units apart) is paired exactly or not at all.
_LARGEST_CELL = 2.0 ** 50


def _row_keys(rows):
    """(k,) uint64 hash of ``rows: (k,3) int64`` (grid cells, or coordinates' float bits): equal
    rows, equal keys (two rows may share a key: the comparison after the lookup drops what does
    not belong)."""
    u = rows.astype(np.uint64)
    h = u[:, 0] * _HASH[0] + u[:, 1] * _HASH[1] + u[:, 2] * _HASH[2]
    h ^= h >> np.uint64(30)
    h *= _MIX[0]
    h ^= h >> np.uint64(27)
    h *= _MIX[1]
    h ^= h >> np.uint64(31)
    return h


def mirror_partners(V, sources, axis=0, tolerance=MIRROR_TOLERANCE):
    """(k,) int64: for each vertex ``sources[i]``, the vertex nearest to its mirror image, or -1.

    ``V: (n,3) float`` positions; ``sources: (k,) int`` vertex indices; ``axis``: the coordinate
    negated (0 = x). The partner is the vertex nearest to the image (coordinate ``axis`` of
    ``V[sources[i]]`` negated), when within ``tolerance`` (length units), else -1; -1 too when the
    nearest is the source itself (a vertex on the mirror plane). The vertices are hashed into
    cells of twice the tolerance, so an image's tolerance ball meets at most 8 cells: linear in
    ``n + k`` and in the vertices found near each image, whatever the mesh's extent (a mesh
    whose vertices lie much closer together than the tolerance, 1e-5 apart, costs seconds per
    100k images). Images with a vertex exactly on them (a mirrored model) are paired by their
    coordinates first; beyond about ``2^51`` tolerances from the origin (4.5e10 at Blender's) only
    those exact pairs are found.

    A vertex with a NaN or infinite coordinate is nobody's partner and has none (the Blender layer
    refuses such meshes before it looks for partners). ``ValueError`` for positions of another
    shape, a source index outside ``0 … n-1`` (-1 is no "last vertex" here), an ``axis`` other
    than 0, 1 or 2, and a ``tolerance`` that is not a finite distance ≥ 0 (0 pairs exact mirror
    images only); ``TypeError`` for positions that are not real numbers.
    """
    V, sources, axis, tolerance = _checked(V, sources, axis, tolerance)
    partners = np.full(len(sources), -1, dtype=np.int64)
    if len(V) == 0 or len(sources) == 0:
        return partners
    images = V[sources]
    images[:, axis] *= -1.0
    images += 0.0  # (-0.0 to 0.0: the same image)
    # A mirrored model's partners sit exactly at the images (Blender's Symmetrize, a Mirror
    # modifier applied): those are found by their coordinates alone, whatever the mesh's density.
    exact = _exact_partners(V, images)
    found = exact >= 0
    partners[found] = np.where(exact[found] == sources[found], -1, exact[found])
    rest = np.flatnonzero(~found)
    if len(rest):
        partners[rest] = _nearest_partners(V, images[rest], sources[rest], tolerance)
    return partners


def _checked(V, sources, axis, tolerance):
    """:func:`mirror_partners`'s arguments checked: ``(V (n,3) float64, sources (k,) int64, axis, tolerance)``."""
    V = np.asarray(V)
    if V.dtype.kind not in "biuf":
        raise TypeError(f"positions must be real numbers, not values of dtype {V.dtype}")
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"positions must have shape (n,3), not {V.shape}")
    V = np.asarray(V, dtype=np.float64)
    sources = _index_array(sources, "sources").reshape(-1)
    if len(sources):
        low, high = int(sources.min()), int(sources.max())
        if low < 0 or high >= len(V):
            raise ValueError(f"source vertex {low if low < 0 else high:,} is outside the {len(V):,} vertices "
                             f"(indices 0 to {len(V) - 1:,})")
    if isinstance(axis, (bool, np.bool_)):
        raise TypeError(f"axis must be 0, 1 or 2 (x, y or z), not {axis!r}")
    try:
        axis = operator.index(axis)
    except TypeError:
        raise TypeError(f"axis must be 0, 1 or 2 (x, y or z), not {axis!r}") from None
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2 (x, y or z), not {axis}")
    tolerance = float(tolerance)
    if not (np.isfinite(tolerance) and tolerance >= 0.0):
        raise ValueError(f"tolerance must be a finite distance of 0 or more, not {tolerance}")
    return V, sources, axis, tolerance


def _exact_partners(V, images):
    """(k,) int64: the lowest-index vertex at exactly each image, or -1 (also when a hash
    collision hides it: :func:`_nearest_partners` then finds it)."""
    coordinates = V + 0.0
    keys = _row_keys(coordinates.view(np.int64))
    order = np.argsort(keys, kind="stable")  # (equal keys: lowest index first)
    sorted_keys = keys[order]
    image_keys = _row_keys(np.ascontiguousarray(images).view(np.int64))
    at = np.minimum(np.searchsorted(sorted_keys, image_keys, side="left"), len(order) - 1)
    candidate = order[at]
    equal = (sorted_keys[at] == image_keys) & np.all(coordinates[candidate] == images, axis=1)
    return np.where(equal, candidate, -1)


def _nearest_partners(V, images, sources, tolerance):
    """:func:`mirror_partners` for ``images: (k,3)`` of ``sources: (k,)``, by distance."""
    result = np.full(len(sources), -1, dtype=np.int64)
    cell = max(2.0 * float(tolerance), np.finfo(float).tiny)
    # One cell size for the whole mesh; the rare vertices too far out for its indices are left
    # out (a coarser grid for their sake crowded the whole mesh into a few cells).
    reach = _LARGEST_CELL * cell
    inside = np.flatnonzero(np.all(np.abs(V) < reach, axis=1))
    keys = _row_keys(np.floor(V[inside] / cell).astype(np.int64))
    by_key = np.argsort(keys, kind="stable")
    order, sorted_keys = inside[by_key], keys[by_key]
    near = np.flatnonzero(np.all(np.abs(images) < reach - cell, axis=1))
    images, sources = images[near], sources[near]
    partners = np.full(len(near), -1, dtype=np.int64)

    scaled = images / cell
    base = np.floor(scaled)
    # The ball of radius tolerance (half a cell) around an image meets the cell it is in and, on
    # each axis, the neighbor on the side it is nearer: 8 cells, from ``base`` shifted so.
    base -= scaled - base < 0.5
    base = base.astype(np.int64)
    starts = np.empty((8, len(sources)), dtype=np.int64)
    counts = np.empty((8, len(sources)), dtype=np.int64)
    for c, corner in enumerate(_CORNERS):
        k = _row_keys(base + corner)
        starts[c] = np.searchsorted(sorted_keys, k, side="left")
        counts[c] = np.searchsorted(sorted_keys, k, side="right") - starts[c]

    per_image = counts.sum(axis=0)
    ends = np.cumsum(per_image)
    begin = 0
    while begin < len(sources):
        # Images begin:stop, their candidates at most _PAIRS_PER_CHUNK (or one image's, if more).
        limit = (ends[begin - 1] if begin else 0) + _PAIRS_PER_CHUNK
        stop = max(int(np.searchsorted(ends, limit, side="right")), begin + 1)
        _nearest_in_chunk(V, images, sources, order, starts[:, begin:stop], counts[:, begin:stop],
                          begin, tolerance, partners)
        begin = stop
    result[near] = partners
    return result


def _nearest_in_chunk(V, images, sources, order, starts, counts, begin, tolerance, partners):
    """Fill ``partners[begin : begin + width]`` from the candidates of those images' 8 cells."""
    width = starts.shape[1]
    count = counts.reshape(-1)  # (8·width,), corner-major
    hits = int(count.sum())
    if hits == 0:
        return
    image = np.repeat(np.tile(np.arange(begin, begin + width), 8), count)
    first = np.repeat(starts.reshape(-1) - (np.cumsum(count) - count), count)  # per hit: its run's start, shifted
    vertex = order[first + np.arange(hits)]
    d = V[vertex] - images[image]
    distance = np.einsum("ij,ij->i", d, d)
    near = distance <= tolerance * tolerance
    image, vertex, distance = image[near], vertex[near], distance[near]
    if len(image) == 0:
        return
    best = np.lexsort((vertex, distance, image))  # per image: nearest first (ties: lowest index)
    image, vertex = image[best], vertex[best]
    keep = np.ones(len(image), dtype=bool)
    keep[1:] = image[1:] != image[:-1]
    image, vertex = image[keep], vertex[keep]
    partners[image] = np.where(vertex == sources[image], -1, vertex)

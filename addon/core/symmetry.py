"""Mirror partners of vertices across a coordinate plane, found by position as Blender's X Mirror finds them.

Blender's Edit-Mode tools with Mesh Symmetry X (``Mesh.use_mirror_x``) move, with each
selected vertex, the unselected vertex at its mirror image: the vertex nearest to the image
``(-x, y, z)``, if it lies within :data:`MIRROR_TOLERANCE` and is not the vertex itself (one on
the mirror plane has no partner). Pure numpy, no bpy.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MIRROR_TOLERANCE", "mirror_partners"]

#: Blender's distance for a mirror partner (its ``KD_THRESH``), in the mesh's own units.
MIRROR_TOLERANCE = 2e-5

# Grid cells per axis at most, so a cell's three indices fit one int64 key: (2^20 + 3)^3 < 2^63.
_CELLS_PER_AXIS = 1 << 20
_NEIGHBOUR_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])


def mirror_partners(V, sources, axis=0, tolerance=MIRROR_TOLERANCE):
    """(k,) int64: for each vertex ``sources[i]``, the vertex nearest to its mirror image, or -1.

    ``V: (n,3) float`` positions; ``sources: (k,) int`` vertex indices; ``axis``: the coordinate
    negated (0 = x). The partner is the vertex nearest to the image (coordinate ``axis`` of
    ``V[sources[i]]`` negated), when within ``tolerance`` (length units), else -1; -1 too when the
    nearest is the source itself (a vertex on the mirror plane). Grid hashing with cells of at
    least 16 ``tolerance``, so an image looks in its own cell and only in the neighbour cells its
    tolerance sphere reaches: O((n + k) log n).
    """
    V = np.asarray(V, dtype=np.float64)
    sources = np.asarray(sources, dtype=np.int64).reshape(-1)
    partners = np.full(len(sources), -1, dtype=np.int64)
    if len(V) == 0 or len(sources) == 0:
        return partners
    images = V[sources]
    images[:, axis] *= -1.0
    low = V.min(axis=0)
    # Cells of 16 tolerances: an image's sphere of radius ``tolerance`` reaches a neighbour cell
    # only within 1/16 of its faces, so few images look beyond their own cell.
    cell = max(16.0 * float(tolerance), float((V.max(axis=0) - low).max()) / (_CELLS_PER_AXIS - 1),
               np.finfo(float).tiny)
    cells = np.floor((V - low) / cell).astype(np.int64)  # (n,3), each in [0, _CELLS_PER_AXIS)
    top = cells.max(axis=0)
    dims = top + 1

    def key(c):
        return (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]

    keys = key(cells)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    # An image far outside the mesh's box has no vertex near it (and its cell would overflow).
    inside = np.all((images >= low - 2 * cell) & (images <= low + (top + 2) * cell), axis=1)
    image_index = np.flatnonzero(inside)
    scaled = (images[image_index] - low) / cell
    image_cells = np.floor(scaled).astype(np.int64)
    within = scaled - image_cells  # (k',3) in [0, 1): where in its cell each image lies
    reach = float(tolerance) / cell
    low_side, high_side = within < reach, within > 1.0 - reach

    found_image, found_vertex = [], []
    for offset in _NEIGHBOUR_OFFSETS:
        # Only images whose tolerance sphere crosses into that neighbour cell look there.
        near_side = np.ones(len(image_index), dtype=bool)
        for a in range(3):
            if offset[a] == -1:
                near_side &= low_side[:, a]
            elif offset[a] == 1:
                near_side &= high_side[:, a]
        c = image_cells[near_side] + offset
        valid = np.all((c >= 0) & (c <= top), axis=1)
        which = image_index[near_side][valid]
        k = key(c[valid])
        start = np.searchsorted(sorted_keys, k, side="left")
        count = np.searchsorted(sorted_keys, k, side="right") - start
        hits = int(count.sum())
        if hits == 0:
            continue
        owner = np.repeat(which, count)
        first = np.repeat(start - (np.cumsum(count) - count), count)  # per hit: its run's start, shifted
        found_image.append(owner)
        found_vertex.append(order[first + np.arange(hits)])
    if not found_image:
        return partners
    image = np.concatenate(found_image)
    vertex = np.concatenate(found_vertex)
    d = V[vertex] - images[image]
    distance = np.sqrt(np.einsum("ij,ij->i", d, d))
    near = distance <= tolerance
    image, vertex, distance = image[near], vertex[near], distance[near]
    best = np.lexsort((vertex, distance, image))  # per image: nearest first (ties: lowest index)
    image, vertex = image[best], vertex[best]
    first = np.ones(len(image), dtype=bool)
    first[1:] = image[1:] != image[:-1]
    image, vertex = image[first], vertex[first]
    partners[image] = np.where(vertex == sources[image], -1, vertex)
    return partners

"""Discrete Laplacians: uniform (graph) and Laplace–Beltrami (cotan).

The public functions take positions ``V: (n,3) float64``; the kernels behind them (names with
``_soa``, and those taking ``X``) take ``X: (3,n)``, one row per coordinate, so each pass runs
over one contiguous row. Results are per vertex and come with ``defined: (n,) bool`` telling
where the value means something: for ``L_U`` every vertex with a neighbor (boundary vertices
too), for ``L_B`` only those off the boundary (``topology.fixed_vertices``), with a positive
area and weight sum.

Sign convention: both Laplacians point from a vertex towards the average of
its neighbors, so on a convex surface they point *inwards* (against the
outward normal). On a sphere of radius r, ``L_B ≈ -(2/r) n``.

Degenerate triangles (area ≤ 1e-12 × longest edge², i.e. zero-area and
collinear triangles, at any scale) contribute nothing to cotan weights and
areas. A vertex whose area is zero or whose cotan weight sum is not positive
is not *defined*: its Laplacian is reported as zero.
"""

from __future__ import annotations

import numpy as np

from .fans import fan_walk
from .gather import ConsecutivePlan, GatherPlan, items_by_owner, owner_tables, plan_order
from .parallel import map_parts, part_slices, sum_parts
from .topology import MeshTopology, check_count, check_vertex_indices, corner_index_by_part, triangle_array

__all__ = [
    "AREA_KINDS",
    "check_finite",
    "check_topology",
    "TriangleGeometry",
    "Workspace",
    "triangle_geometry",
    "vertex_areas",
    "uniform_laplacian",
    "cotan_laplacian_terms",
    "laplace_beltrami",
]

AREA_KINDS = ("barycentric", "voronoi")

#: Relative threshold below which a triangle counts as degenerate.
DEGENERATE_RELATIVE_AREA = 1e-12


#: Coordinates Lapis computes with: areas square the cross products of edge vectors (length⁴),
#: which must stay within float64 (1e±308); Blender's own float32 positions stop at 3e38.
MAX_COORDINATE = 1e60
MIN_COORDINATE = 1e-60


def check_topology(topology):
    """``topology`` if it is a :class:`~.topology.MeshTopology` (a :class:`~.manifold.RobustTopology`
    too), else ``TypeError`` saying how to make one (a raw ``(m,3)`` triangle array is the usual
    mistake: it failed deep inside with numpy's "no attribute 'n_vertices'")."""
    if not isinstance(topology, MeshTopology):
        raise TypeError("topology must be a MeshTopology, e.g. MeshTopology.from_triangles(len(V), F), "
                        f"not {type(topology).__name__}")
    return topology


def check_finite(V, topology=None):
    """``V`` as contiguous ``(n,3) float64``; ``ValueError`` for another shape, for NaN or infinite
    coordinates (naming how many vertices have them), for coordinates beyond
    :data:`MAX_COORDINATE` (or all below :data:`MIN_COORDINATE`), and for a row count other than
    the ``topology``'s vertex count (the kernels gather without bounds checks: a mismatch would
    read or drop rows silently). ``TypeError`` for positions that are not real numbers (complex,
    Python objects such as ``None``, strings) and for a ``topology`` that is not a
    :class:`~.topology.MeshTopology` (:func:`check_topology`).

    One pass for the checks: the largest and smallest coordinate (NaN and inf among them show
    there; only then are the vertices counted).
    """
    if topology is not None:
        check_topology(topology)
    try:
        V = np.asarray(V)
    except ValueError:  # (numpy's "inhomogeneous shape")
        raise ValueError("positions must be an (n,3) array of numbers, not rows of different lengths") from None
    if V.dtype.kind not in "biuf":
        if V.dtype.kind == "c":
            what = f"complex numbers ({V.dtype}; V.real if their imaginary parts are 0)"
        elif V.dtype.kind == "O":
            what = "Python objects (dtype object: None or other non-numbers among them?)"
        else:
            what = f"values of dtype {V.dtype}"
        raise TypeError(f"positions must be real numbers, not {what}")
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"positions must have shape (n,3), not {V.shape}")
    if topology is not None and len(V) != topology.n_vertices:
        raise ValueError(f"positions have {len(V):,} rows but the topology has {topology.n_vertices:,} vertices")
    largest = largest_magnitude(V)  # (NaN if any is NaN)
    if not largest <= MAX_COORDINATE:
        count = int((~np.isfinite(V).all(axis=1)).sum())
        if count:
            raise ValueError(
                f"{count:,} {'vertices' if count != 1 else 'vertex'} "
                f"{'have' if count != 1 else 'has'} NaN or infinite coordinates; "
                "fix or delete them first"
            )
    if largest > MAX_COORDINATE or 0.0 < largest < MIN_COORDINATE:
        raise ValueError(f"coordinates up to {largest:.3g} in magnitude: beyond 1e{round(np.log10(MAX_COORDINATE))} "
                         f"or below 1e{round(np.log10(MIN_COORDINATE))} the fourth powers of edge lengths in "
                         "triangle areas leave float64's range; rescale the mesh first")
    return np.ascontiguousarray(V, dtype=np.float64)


class Workspace:
    """Named scratch arrays, reused across calls (smoothing iterations).

    At a million vertices a fresh 16 MB temporary costs about as much in page
    faults as the arithmetic on it, so the iterative kernels write into
    arrays kept here (``out=``) instead of allocating new ones each time.
    """

    def __init__(self):
        self._arrays = {}

    def get(self, name, shape, dtype=np.float64):
        a = self._arrays.get(name)
        if a is None or a.shape != shape or a.dtype != dtype:
            a = self._arrays[name] = np.empty(shape, dtype=dtype)
        return a

    def get_workspace(self, name):
        """A nested :class:`Workspace` (e.g. for block-sized scratch arrays)."""
        w = self._arrays.get(name)
        if not isinstance(w, Workspace):
            w = self._arrays[name] = Workspace()
        return w


def _take(source, index, out):
    # mode="clip" lets numpy gather straight into ``out`` (mode="raise" buffers it: 2-3x slower).
    # Indices are range-checked once, by MeshTopology.
    return np.take(source, index, out=out, mode="clip")


def _dot3(a, b, out, tmp):
    """Row-wise dot product of two (3,m) coordinate arrays into ``out`` (m,)."""
    np.multiply(a[0], b[0], out=out)
    np.multiply(a[1], b[1], out=tmp)
    out += tmp
    np.multiply(a[2], b[2], out=tmp)
    out += tmp
    return out


class TriangleGeometry:
    """Per-triangle quantities of one geometric state.

    Attributes:
        double_area: (m,) float64, twice the triangle area (``|e1 × e2|``), 0 on degenerate triangles
        cot: (m,3) float64, cotangent of the angle at each corner (0 on degenerate triangles)
        sq_len: (m,3) float64, squared length of the edge opposite each corner
        valid: (m,) bool, False for degenerate triangles
        normal: (m,3) float64, unnormalized normal ``(p1-p0) × (p2-p0)`` (None in the kernels'
            blocks that do not sum normals)
        dot: (m,3) float64, dot product of the two edge vectors at each corner
        edge_vectors: (3,3,m) float64, ``edge_vectors[k, c]`` is coordinate ``c`` of ``e_k``, the
            edge opposite corner ``k`` (``e_0 = p2 - p1``, ``e_1 = p0 - p2``, ``e_2 = p1 - p0``)
        raw_double_area: (m,) float64, ``|e1 × e2|`` also on degenerate triangles
        all_valid: bool, no triangle is degenerate (``valid.all()``)
        thin: (m,) bool, triangles no higher over their longest edge than the rounding of their
            corners' coordinates, or None (see ``_triangle_geometry_soa``)

    The (m,3) arrays are transposed views of (3,m) arrays: the kernels work
    coordinate by coordinate on contiguous rows.
    """

    __slots__ = ("double_area", "cot", "sq_len", "valid", "normal", "dot", "edge_vectors",
                 "raw_double_area", "all_valid", "thin")


def _checked_triangles(triangles, n):
    """(3,m) contiguous int64 corners of ``triangles: (m,3)``, whole vertex indices from 0 to
    ``n - 1``; ``ValueError`` otherwise (the kernels' gathers clip an index beyond the last row to
    it, silently: a raw triangle array has not been checked by a :class:`~.topology.MeshTopology`)."""
    T = triangle_array(triangles)
    check_vertex_indices(T, n, "a triangle")
    return np.ascontiguousarray(T.T)


def _check_geometry(geometry, m, owner="the triangle array"):
    """``ValueError`` unless ``geometry`` (a :class:`TriangleGeometry`) has ``m`` triangles, as
    ``owner`` has (another mesh's geometry would be summed into these vertices)."""
    count = len(geometry.double_area)
    if count != m:
        raise ValueError(f"the geometry has {count:,} triangles but {owner} has {m:,}: pass the TriangleGeometry "
                         "of these positions and triangles (triangle_geometry(V, triangles)), or none")


def triangle_geometry(V, triangles, workspace=None):
    """Edge vectors, areas and corner cotangents of ``triangles: (m,3) int`` at ``V: (n,3) float``.

    ``ValueError`` for positions :func:`check_finite` refuses and for triangles of another shape or
    with an index outside ``0 … n-1``. ``workspace`` (a :class:`Workspace`) keeps the arrays for
    reuse by the next call; the returned geometry then stays valid only until that next call.
    """
    V = check_finite(V)
    T = _checked_triangles(triangles, len(V))
    return _triangle_geometry_soa(np.ascontiguousarray(V.T), T, workspace or Workspace())


def geometry_of(X, topology, workspace=None):
    """:func:`triangle_geometry` of ``topology``'s triangles at ``X: (3,n)`` float64 positions that
    :func:`check_finite` has passed (the kernels' own: no checks, e.g. once per solver step)."""
    return _triangle_geometry_soa(X, topology.corners_by_triangle_corner, workspace or Workspace())


def _triangle_geometry_soa(X, T, work, lengths=True, thin_rounding=None, thin_bound=None, normals=True):
    """:func:`triangle_geometry` from ``X: (3,n)`` positions and ``T: (3,m)`` corners.

    ``lengths=False`` (the smoothers, which need no edge lengths) leaves ``sq_len`` out: 15 fewer
    array passes. The degeneracy threshold's longest edge comes from the corner dot products
    either way (``|e_k|² = dot_{k+1} + dot_{k+2}`` since the edges add up to zero).
    ``thin_rounding`` (relative, e.g. ``4 · 2^-24``): also mark, as ``thin`` (m,) bool, the
    triangles whose height over their longest edge is at most that times their largest corner
    coordinate (the rounding of their own corners; else ``thin`` is None). They stay ``valid``.
    ``thin_bound``: a length no triangle's such height exceeds (``thin_rounding · max|X|``).
    ``normals=False`` (every kernel but the normal sums) leaves ``normal`` out (None): the areas
    come from the corner dot products (:func:`_squared_double_areas`) either way.
    """
    m = T.shape[1]
    p = work.get("corner_coordinate", (3, m))
    e = work.get("edge_vectors", (3, 3, m))
    for c in range(3):
        for k in range(3):
            _take(X[c], T[k], p[k])
        np.subtract(p[2], p[1], out=e[0, c])  # e_k is the edge opposite corner k
        np.subtract(p[0], p[2], out=e[1, c])
        np.subtract(p[1], p[0], out=e[2, c])
    tmp = p[0]
    dot = work.get("dot", (3, m))
    for k in range(3):
        # The angle at corner k is between edges e_{k+1} and -e_{k+2}.
        np.negative(_dot3(e[(k + 1) % 3], e[(k + 2) % 3], dot[k], tmp), out=dot[k])
    sq = None
    if lengths:
        sq = work.get("sq_len", (3, m))
        for k in range(3):
            _dot3(e[k], e[k], sq[k], tmp)
    # The longest edge², max_k (dot_{k+1} + dot_{k+2}) = Σ dot - min dot, from the dot products
    # with or without ``sq``: the same bits on every path, so a triangle's area (whose formula
    # it chooses) and validity do not depend on which kernel computed them.
    threshold = np.minimum(dot[0], dot[1], out=p[1])
    np.minimum(threshold, dot[2], out=threshold)
    np.subtract(np.add(dot[0], dot[1], out=tmp), threshold, out=tmp)
    threshold = np.add(tmp, dot[2], out=work.get("longest", (m,)))
    raw_double_area = work.get("raw_double_area", (m,))  # (squared so far)
    _squared_double_areas(dot, threshold, e, raw_double_area, tmp)
    normal = _cross_products(e[1], e[2], work.get("normal", (3, m)), tmp) if normals else None
    thin = None
    # height = |e1 × e2| / longest: thin where |e1 × e2|² ≤ h² · longest². Two reductions say
    # whether any triangle of the block can be, by the bound (almost never: then no mask is
    # made); the few that can are judged by their own corners' rounding.
    if thin_rounding is not None and m and raw_double_area.min() <= float(thin_bound) ** 2 * threshold.max():
        limit = np.multiply(threshold, float(thin_bound) ** 2, out=p[1])
        thin = np.less_equal(raw_double_area, limit, out=work.get("thin", (m,), bool))
        maybe = np.flatnonzero(thin)
        if len(maybe):
            corners = T[:, maybe]
            largest = np.max([np.abs(X[c][corners]).max(axis=0) for c in range(3)], axis=0)
            own = (thin_rounding * largest) ** 2 * threshold[maybe]
            thin[maybe] = raw_double_area[maybe] <= own
    np.sqrt(raw_double_area, out=raw_double_area)
    threshold *= 2.0 * DEGENERATE_RELATIVE_AREA
    valid = np.greater(raw_double_area, threshold, out=work.get("valid", (m,), bool))
    cot = work.get("cot", (3, m))
    all_valid = bool(valid.all())
    if all_valid:  # the usual case: plain (unmasked) arithmetic is several times faster
        double_area = raw_double_area
        np.divide(dot, raw_double_area, out=cot)
    else:
        double_area = np.where(valid, raw_double_area, 0.0)
        np.divide(dot, np.where(valid, raw_double_area, 1.0), out=cot)
        cot[:, ~valid] = 0.0
    g = TriangleGeometry()
    g.double_area = double_area
    g.cot = cot.T
    g.sq_len = None if sq is None else sq.T
    g.valid = valid
    g.normal = None if normal is None else normal.T
    g.dot = dot.T
    g.edge_vectors = e
    g.raw_double_area = raw_double_area
    g.all_valid = all_valid
    g.thin = thin
    return g


def _cross_products(u, w, out, tmp):
    """``u × w`` (3,m) of two (3,m) coordinate arrays into ``out`` (``tmp``: (m,) scratch). A
    triangle's normal ``(p1 - p0) × (p2 - p0) = e2 × (-e1)`` is ``e_1 × e_2`` of its edge vectors."""
    for c in range(3):
        a, b = (c + 1) % 3, (c + 2) % 3
        np.multiply(u[a], w[b], out=out[c])
        np.multiply(u[b], w[a], out=tmp)
        out[c] -= tmp
    return out


#: ``|e_1 × e_2|²`` from the corner dot products is trusted where it is at least this share of
#: the longest edge's fourth power (a needle under about 1.8° or a cap whose two small angles are
#: under about 3.6° falls below it, and gets the cross product).
IDENTITY_TRUSTED_SHARE = 1e-3


def _squared_double_areas(dot, longest, e, out, tmp):
    """``|e_1 × e_2|²`` (m,) into ``out``, from the corner dot products ``dot: (3,m)`` where
    that is exact to rounding, else from the cross product of the edge vectors ``e: (3,3,m)``.

    With ``d_k = -e_{k+1}·e_{k+2}`` and ``|e_k|² = d_{k+1} + d_{k+2}``, Lagrange's identity
    ``|a × b|² = |a|²|b|² - (a·b)²`` gives ``d_0 d_1 + d_1 d_2 + d_2 d_0``: 5 array passes
    instead of the cross product's 14. It cancels on thin triangles (relative error about
    ``6e-17 / s`` on random triangles, up to about ``2.2e-16 / s`` at worst, where ``s = |e_1 ×
    e_2|² / ℓ⁴``, ``ℓ`` the longest edge, ``longest = ℓ²``), so it is used only where ``s`` ≥
    :data:`IDENTITY_TRUSTED_SHARE` (there at most about 2e-13; 1e-13 is the worst found), and
    flatter triangles (the degenerate ones among them) get the cross product.
    """
    np.multiply(dot[0], dot[1], out=out)
    np.multiply(dot[1], dot[2], out=tmp)
    out += tmp
    np.multiply(dot[2], dot[0], out=tmp)
    out += tmp
    if not len(out):
        return out
    largest = float(longest.max())
    # The same rounding as the per-triangle test below, so that a triangle gets the same bits
    # whichever block it is in. (Products of floats, not **: inf instead of an OverflowError.)
    if out.min() >= largest * largest * IDENTITY_TRUSTED_SHARE:
        return out  # the usual case: two reductions say every triangle of the block is trusted
    np.multiply(longest, longest, out=tmp)
    tmp *= IDENTITY_TRUSTED_SHARE
    thinner = np.flatnonzero(out < tmp)
    if len(thinner):
        scratch = np.empty(len(thinner))
        cross = _cross_products(e[1][:, thinner], e[2][:, thinner], np.empty((3, len(thinner))), scratch)
        out[thinner] = _dot3(cross, cross, np.empty(len(thinner)), scratch)
    return out


def corner_angles(geometry):
    """(m,3) float64 interior angle at each corner, in radians, from ``atan2(|cross|, dot)``.

    Degenerate triangles keep their limiting angles (e.g. 0, 0, π for a
    collinear triangle), so angle sums around a vertex stay consistent.
    """
    g = geometry
    return np.arctan2(g.raw_double_area, g.dot.T).T


def _corner_sum(T, per_corner, n):
    """Sum per-corner values ``(3,m)`` into their vertices ``T: (3,m)``: (n,) float64."""
    return np.bincount(T.reshape(-1), weights=np.ascontiguousarray(per_corner).reshape(-1), minlength=n)


def vertex_areas(n, triangles, geometry, area="barycentric"):
    """Per-vertex area ``A(v)``: (n,) float64, in squared length units.

    ``'barycentric'``: one third of the incident triangle areas (the reference).
    ``'voronoi'``: mixed Voronoi area of Meyer, Desbrun, Schröder and Barr
    (2003): the Voronoi region for non-obtuse triangles, and for an obtuse
    triangle half its area at the obtuse corner and a quarter at the others.
    Both partition the total surface area.

    ``n``: the vertex count (an int ≥ 0); ``triangles: (m,3) int`` with indices below ``n``;
    ``geometry``: their :func:`triangle_geometry` (``ValueError`` for another triangle count).
    """
    n = check_count(n, "n")
    T = _checked_triangles(triangles, n)
    _check_geometry(geometry, T.shape[1])
    return _vertex_areas_soa(n, T, geometry, area)


def _vertex_areas_soa(n, T, geometry, area):
    """:func:`vertex_areas` with ``T: (3,m)`` corners."""
    g = geometry
    tri_area = 0.5 * g.double_area  # 0 on degenerate triangles
    if area == "barycentric":
        third = tri_area / 3.0
        return sum(np.bincount(T[k], weights=third, minlength=n) for k in range(3))
    if area != "voronoi":
        raise ValueError(f"area must be one of {AREA_KINDS}, not {area!r}")
    cot, sq = g.cot.T, g.sq_len.T
    # Voronoi part at corner k: (|e_{k+1}|² cot_{k+1} + |e_{k+2}|² cot_{k+2}) / 8.
    weighted = sq * cot
    voronoi = (np.roll(weighted, -1, axis=0) + np.roll(weighted, -2, axis=0)) / 8.0
    obtuse_corner = g.dot.T < 0.0
    obtuse = obtuse_corner.any(axis=0)
    fallback = np.where(obtuse_corner, 0.5, 0.25) * tri_area
    per_corner = np.where(obtuse, fallback, voronoi)
    per_corner[:, ~g.valid] = 0.0
    return _corner_sum(T, per_corner, n)


def _neighbor_sums(X, topology, work):
    """``Σ_i x_i`` over each vertex's edge neighbors, per coordinate: (3,n) from ``X: (3,n)``.

    (Cutting this into parts on threads was measured: no faster on 2 cores; gather and
    scatter of 6M values are bound by memory bandwidth, not by the core.)
    """
    target, source = topology.directed_edges
    n = topology.n_vertices
    gathered = work.get("neighbor", source.shape)
    S = work.get("neighbor_sum", (3, n))
    for c in range(3):
        S[c] = np.bincount(target, weights=_take(X[c], source, gathered), minlength=n)
    return S


def _neighbours_by_vertex(edges, n):
    """(2E,) int64: every vertex's edge neighbors in ascending order, vertex after vertex (CSR).

    ``edges (E,2)`` sorted by ``(a, b)`` with ``a < b`` already lists each vertex's larger
    neighbors in order; only the smaller ones need a sort (of E keys, not 2E).
    """
    a, b = edges[:, 0], edges[:, 1]
    smaller_count = np.bincount(b, minlength=n)  # neighbors below each vertex
    valence = smaller_count + np.bincount(a, minlength=n)
    first = np.cumsum(valence) - valence
    out = np.empty(2 * len(edges), dtype=np.int64)
    E = len(edges)
    if 2 * int(max(n, 1)).bit_length() <= 63:
        keys = b * np.int64(n) + a
        keys.sort()
        v = np.repeat(np.arange(n, dtype=np.int64), smaller_count)
        smaller = keys - v * np.int64(n)
    else:
        order = np.lexsort((a, b))
        v, smaller = b[order], a[order]
    # Entry j of the sorted lower list is rank j - (its vertex's first lower entry) at that vertex.
    lower_start = np.cumsum(smaller_count) - smaller_count
    out[(first - lower_start)[v] + np.arange(E, dtype=np.int64)] = smaller
    upper_start = np.cumsum(valence - smaller_count) - (valence - smaller_count)
    out[(first + smaller_count - upper_start)[a] + np.arange(E, dtype=np.int64)] = b
    return out


def _map_in_parts(function, a):
    """``function(a)`` for a ``function`` of an int64 array that works element by element (gathers),
    part by part on all cores (random gathers run twice as fast on two)."""
    flat = np.ascontiguousarray(a).reshape(-1)
    out = np.empty(a.shape, dtype=np.int64)
    out_flat = out.reshape(-1)  # a view: out is C-contiguous

    def run(part):
        out_flat[part] = function(flat[part])

    map_parts(run, part_slices(len(flat)))
    return out


def _walked_and_rest(topology):
    """The fan walk's tables (:func:`.fans.fan_walk`) and an (n,) bool of the referenced vertices
    it did not list (boundary, non-manifold, bow-tie, very high valence): those few need a sort."""
    walk = fan_walk(topology)
    rest = topology.referenced_vertices.copy()
    for members, _ in walk.tables:
        rest[members] = False
    return walk.tables, rest


def _neighbour_tables(topology):
    """``(walked, others)``: ``(members (k,), rows (d,k))`` tables of the vertices' edge
    neighbors. ``walked`` lists corners (a neighbor is ``corner_verts[next_corner[c]]``),
    ``others`` vertex ids.

    Around a vertex the fan walk visited, the corners' next corners are its neighbors, each
    once (every edge there has exactly two polygons): no sort of the edges. The other vertices'
    neighbors come from the edge table.
    """
    n = topology.n_vertices
    walked, rest = _walked_and_rest(topology)
    others = []
    if rest.any():
        edges = topology.edges  # (E,2), a < b, sorted by (a, b)
        edges = edges[rest[edges[:, 0]] | rest[edges[:, 1]]]
        counts = np.bincount(edges.reshape(-1), minlength=n)
        # Those edges also list their walked ends' neighbors, in part: leave them out.
        keep = np.repeat(rest, counts)
        others = owner_tables(np.where(rest, counts, 0), _neighbours_by_vertex(edges, n)[keep])
    return walked, others


def uniform_plan(topology):
    """The vertices' edge neighbors as a :class:`~.gather.ConsecutivePlan` (in plan order),
    cached with the topology: what the uniform Laplacian's evaluations and iterations run on."""

    def build():
        walked, others = _neighbour_tables(topology)
        order, rank = plan_order([members for members, _ in walked + others], topology.n_vertices)
        cv, next_corner = topology.corner_verts, topology.next_corner
        tables = [(members, _map_in_parts(lambda c: rank[cv[next_corner[c]]], corners)) for members, corners in walked]
        tables += [(members, _map_in_parts(lambda v: rank[v], rows)) for members, rows in others]
        return ConsecutivePlan(tables, order, rank)

    return topology.cached("uniform_plan", build)


def corner_plan(topology):
    """:class:`~.gather.GatherPlan` of each vertex's triangle corners, as ids ``k*m + t`` into
    each row of a ``(w, 3, m)`` per-corner table (cached with the topology).

    On an all-triangle mesh the fan walk already listed the corners of most vertices (polygon
    corner ``3t + k`` is corner ``k`` of triangle ``t``); only the others are sorted.
    """

    def build():
        owners = topology.corners_by_triangle_corner.reshape(-1)
        n = topology.n_vertices
        if not topology.triangles_are_corners:
            return GatherPlan(np.bincount(owners, minlength=n), items_by_owner(owners, n))
        m = topology.n_triangles
        walked, rest = _walked_and_rest(topology)

        def ids_of(corners):
            triangle = corners // 3
            ids = corners - 3 * triangle  # the corner's place k in its triangle
            ids *= m
            ids += triangle
            return ids

        tables = [(members, _map_in_parts(ids_of, corners)) for members, corners in walked]
        if rest.any():
            ids = np.flatnonzero(rest[owners])
            counts = np.bincount(owners[ids], minlength=n)
            tables += owner_tables(counts, ids[items_by_owner(owners[ids], n)])
        return GatherPlan.from_tables(tables)

    return topology.cached("corner_plan", build)


class CotanPlan:
    """The Laplace–Beltrami iterations' connectivity, in *plan order*: the vertices renumbered
    (:func:`~.gather.plan_order`) so that every chunk of the :func:`corner_plan` owns consecutive
    vertices. Each chunk's sums are then one contiguous run, and an iteration updates those
    vertices as soon as they are summed, in the CPU cache (:meth:`~.gather.GatherPlan.sums_by_row`
    with ``apply``); vertex order scattered over chunks made that a scattered copy of 4 rows.

    Attributes: ``plan`` (a :class:`~.gather.GatherPlan`, owners in plan order, the same rows as
    the corner plan's), ``order, rank: (n,) int64`` (:func:`~.gather.plan_order`), ``triangles:
    (3,m) int64`` the triangle corners in plan order.
    """

    def __init__(self, topology):
        corners = corner_plan(topology)
        self.order, self.rank = plan_order([members for _, members, _ in corners.chunks], topology.n_vertices)
        self.plan = GatherPlan.from_chunks([(d, self.rank[members], rows) for d, members, rows in corners.chunks])
        rank = self.rank
        self.triangles = _map_in_parts(lambda v: rank[v], topology.corners_by_triangle_corner)

    def to_plan_order(self, V):
        """``V: (n,3)`` as ``X: (3,n)`` float64 in plan order (a copy)."""
        X = np.empty((3, len(V)))
        for c in range(3):
            np.take(V[:, c], self.order, out=X[c], mode="clip")
        return X

    def from_plan_order(self, X):
        """``X: (3,n)`` in plan order as ``V: (n,3)`` float64 in vertex order (a copy)."""
        V = np.empty((X.shape[1], 3))
        for c in range(3):
            np.take(X[c], self.rank, out=V[:, c], mode="clip")
        return V


def cotan_plan(topology):
    """The topology's :class:`CotanPlan` (cached with it)."""
    return topology.cached("cotan_plan", lambda: CotanPlan(topology))


def _uniform_laplacian_soa(X, topology, work):
    """``L_U`` as (3,n) from ``X: (3,n)``; 0 where the vertex has no neighbor.

    Gather and ``bincount`` per coordinate: one evaluation with nothing to build (the iterations,
    and topologies with ``sums_on_plans``, use :func:`uniform_laplacian_points` and a plan).
    """
    valence = topology.valence
    defined = valence > 0
    L = work.get("uniform_laplacian", X.shape)
    S = _neighbor_sums(X, topology, work)
    all_defined = defined.all()
    count = valence if all_defined else np.maximum(valence, 1)
    for c in range(3):
        np.divide(S[c], count, out=L[c])
        L[c] -= X[c]
    if not all_defined:
        L[:, ~defined] = 0.0
    return L, defined


def uniform_laplacian_points(P, topology, work):
    """``L_U`` as (n,3) from positions ``P: (n,3)`` float64; 0 where the vertex has no neighbor.

    One evaluation on the :func:`uniform_plan` (each vertex gathers its neighbors' rows and
    adds them chunk by chunk, :mod:`.gather`), as ``L = (1/N)·Σ x_j - x``. The smoothers' iterations
    run the same plan on positions kept in plan order (:func:`.smoothing.smooth_uniform`).
    Returns ``(L, defined)``; ``L`` is one of ``work``'s arrays.
    """
    plan = uniform_plan(topology)
    valence = topology.valence
    defined = valence > 0
    inverse_valence = work.get("inverse_valence", (len(valence), 1))
    np.divide(1.0, np.maximum(valence, 1)[plan.order, None], out=inverse_valence)
    ordered = plan.to_plan_order(P, work.get("plan_order_points", P.shape))
    L_ordered = plan.blend(ordered, -1.0, inverse_valence, work.get("plan_order_laplacian", P.shape))
    L = plan.from_plan_order(L_ordered, work.get("uniform_laplacian_points", P.shape))
    if not defined.all():
        L[~defined] = 0.0
    return L, defined


def uniform_laplacian(V, topology):
    """Uniform Laplacian ``L_U(v) = (1/N) Σ_i (x_i - x)`` over polygon-edge neighbors.

    Returns ``(L (n,3) float64, defined (n,) bool)``; vertices without
    neighbors are undefined and get ``L = 0`` (boundary vertices are defined here;
    :func:`~.curvature.uniform_mean_curvature` leaves them undefined, as every curvature does).
    Summed on the :func:`uniform_plan` when the topology has ``sums_on_plans`` (the Blender
    layer's), else by ``bincount``: one way per topology, so the same bits every time.
    """
    V = check_finite(V, topology)
    if topology.sums_on_plans:
        return uniform_laplacian_points(V, topology, Workspace())
    X = np.ascontiguousarray(V.T)
    L, defined = _uniform_laplacian_soa(X, topology, Workspace())
    return L.T, defined


def _cotan_corner_values(geometry, out, f):
    """Per-corner cotan terms of a set of triangles into ``out: (4,3,m)``.

    ``out[c, k]`` (c < 3) is coordinate c of what the vertex at corner k receives,
    ``cot_{k+2} (x_{k+1} - x) + cot_{k+1} (x_{k+2} - x)``, and ``out[3, k]`` its weight
    ``cot_{k+1} + cot_{k+2}``. ``f: (3,m)`` is scratch.
    """
    cot = geometry.cot.T  # (3,m)
    e = geometry.edge_vectors
    # = f_{k+2} - f_{k+1} with f_j = cot_j e_j (e.g. corner 0: x1 - x0 = e2, x2 - x0 = -e1).
    for c in range(3):
        np.multiply(cot, e[:, c], out=f)
        for k in range(3):
            np.subtract(f[(k + 2) % 3], f[(k + 1) % 3], out=out[c, k])
    for k in range(3):
        np.add(cot[(k + 1) % 3], cot[(k + 2) % 3], out=out[3, k])
    return out


def _scatter_corner_values(T, values, n, work):
    """``(S (3,n), W (n,))``: the per-corner values ``(4,3,m)`` summed into the corners' vertices."""
    index = T.reshape(-1)
    S = work.get("cotan_sum", (3, n))
    for c in range(3):
        S[c] = np.bincount(index, weights=values[c].reshape(-1), minlength=n)
    return S, np.bincount(index, weights=values[3].reshape(-1), minlength=n)


def _cotan_terms_soa(T, geometry, n, work):
    """``(S (3,n), W (n,))`` of :func:`cotan_laplacian_terms` from ``T: (3,m)`` corners."""
    m = T.shape[1]
    values = _cotan_corner_values(geometry, work.get("corner_values", (4, 3, m)),
                                  work.get("weighted_edge", (3, m)))
    return _scatter_corner_values(T, values, n, work)


#: Triangles per block of the blocked kernels: a block's scratch arrays (~30 of 64 KB) stay
#: in the CPU cache, which makes the elementwise work about 1.5x faster at 1M.
BLOCK_TRIANGLES = 8192
#: Triangles per block when the work runs in threads (:mod:`.parallel`): threads take turns
#: for the GIL between numpy calls, so fewer, bigger calls (8192 made two threads slower than
#: one; 32768 was the fastest of 16k-64k on 2 cores).
THREADED_BLOCK_TRIANGLES = 32768


def cotan_direction_pull(X, topology, work):
    """``L̄_B = Σ w_i (x_i - x) / Σ w_i`` as (3,n) from ``X: (3,n)``; 0 where ``Σ w_i ≤ 0``.

    One evaluation in vertex order: :func:`vertex_sums` of the cotan terms with the topology's
    :func:`corner_plan` (each vertex gathers its corners' rows; on all cores, identical for
    any number of threads), reusing ``work``'s arrays from one call to the next. The smoothing
    iterations compute the same bits in plan order, fused with their update
    (:func:`.smoothing._iterate_cotan`, tested against this).
    """
    S, W = vertex_sums(X, topology.corners_by_triangle_corner, ("cotan",), work=work,
                       plan=corner_plan(topology))["cotan"]
    ok = W > 0.0
    all_ok = ok.all()
    L = work.get("cotan_direction", X.shape)
    for c in range(3):
        np.divide(S[c], W if all_ok else np.where(ok, W, 1.0), out=L[c])
    if not all_ok:
        L[:, ~ok] = 0.0
    return L


#: What :func:`vertex_sums` can add up per vertex, and how many rows each takes.
VERTEX_SUMS = {"cotan": 4, "area": 1, "angle": 1, "normal": 3}


def largest_magnitude(X):
    """``max |x|`` over every coordinate of ``X`` (any shape; 0.0 when empty), without an
    ``abs`` temporary the size of ``X``."""
    if not X.size:
        return 0.0
    return max(float(X.max()), -float(X.min()))


def vertex_sums(X, T, quantities, area="barycentric", work=None, corner_parts=None, plan=None, thin_rounding=None):
    """Per-vertex sums over the incident triangles, in one blocked pass on all cores.

    ``X: (3,n)`` positions, ``T: (3,m)`` triangle corners. ``quantities`` names what to sum:

    - ``"cotan"``: ``(S, W (n,))``, ``S`` a list of the three (n,) coordinate rows of the
      :func:`cotan_laplacian_terms` sums;
    - ``"area"``: ``A (n,)``, the vertex area of kind ``area`` (see :func:`vertex_areas`);
    - ``"angle"``: ``(n,)`` the sum of the interior angles at the vertex (radians);
    - ``"normal"``: a list of three (n,) rows, the sum of the (unnormalized) normals of the
      valid triangles.

    Returns a dict of those, and under ``"degenerate"`` the (k,) int64 ascending indices of the
    degenerate triangles (relative area ≤ :data:`DEGENERATE_RELATIVE_AREA`: collinear or
    coincident corners), which add nothing to any sum, and, if ``thin_rounding`` (relative) is
    given, of those no higher over their longest edge than that times their largest corner
    coordinate, which do. The same numbers as the whole-mesh functions up to rounding;
    each block's scratch arrays stay in the CPU cache (at 1M vertices 3-4x faster).
    ``corner_parts``: :attr:`MeshTopology.corner_index_by_part` (else made from ``T``).
    ``plan``: the topology's :func:`corner_plan`: the corners' values are then gathered per
    vertex (:mod:`.gather`) instead of summed with one ``bincount`` per row.
    """
    work = work or Workspace()
    n = X.shape[1]
    if plan is not None:
        table, rows, degenerate = corner_table(X, T, quantities, area, work, thin_rounding)
        n_rows = len(table)
        pulled = work.get("vertex_rows", (n_rows, n))
        # Vertices without corners sum to 0. When every vertex has corners every row is written:
        # no 32 MB fill per Laplace-Beltrami iteration at 1M.
        if plan.n_owners < n:
            pulled[...] = 0.0
        # Row by row: the blocks write contiguous rows (an (R, rows) table made them write
        # strided: 10% slower per Laplace-Beltrami iteration at 1M, same sums).
        plan.sums_by_row(table.reshape(n_rows, -1), pulled, parts=len(part_slices(T.shape[1])))
        total = list(pulled)
    else:
        corner_parts = corner_parts or corner_index_by_part(T)
        sums, rows, degenerate = _corner_values_by_part(
            X, T, quantities, area, work, thin_rounding,
            lambda p, values: [np.bincount(corner_parts[p], weights=values[r].reshape(-1), minlength=n)
                               for r in range(len(values))])
        total = [sum_parts([s[r] for s in sums]) for r in range(len(sums[0]))]
    result = {"degenerate": degenerate}
    for q, r in rows.items():
        if q == "cotan":  # coordinate rows as a list, not stacked: a (3,n) copy cost 0.1 s at 1M
            result[q] = (total[r.start:r.start + 3], total[r.start + 3])
        elif q == "normal":
            result[q] = total[r]
        else:
            result[q] = total[r.start]
    return result


def corner_table(X, T, quantities, area="barycentric", work=None, thin_rounding=None):
    """``(table (R,3,m), rows, degenerate)``: the per-corner values :func:`vertex_sums` adds up,
    ``table[r, k, t]`` row ``r`` of corner ``k`` of triangle ``t``, ``rows`` the dict of each
    quantity's ``slice`` of rows (:data:`VERTEX_SUMS`), ``degenerate`` as there. The table is
    ``work``'s (reused by the next call); filled in blocks on all cores."""
    work = work or Workspace()
    _, rows, degenerate = _corner_values_by_part(X, T, quantities, area, work, thin_rounding, None)
    return work.get("corner_table", (sum(VERTEX_SUMS[q] for q in rows), 3, T.shape[1])), rows, degenerate


def _corner_values_by_part(X, T, quantities, area, work, thin_rounding, sum_part):
    """The per-corner values of :func:`vertex_sums`, block by block, part by part on all cores:
    ``(per_part, rows, degenerate)``. With ``sum_part(p, values (R,3,k))`` each part's values are
    its own array and ``per_part`` lists what ``sum_part`` made of them; without (None), every
    part writes its rows of ``work``'s ``"corner_table"`` ``(R,3,m)`` and ``per_part`` is None."""
    if area not in AREA_KINDS:
        raise ValueError(f"area must be one of {AREA_KINDS}, not {area!r}")
    m = T.shape[1]
    rows = {}
    for q in quantities:
        rows[q] = slice(sum(VERTEX_SUMS[p] for p in rows), sum(VERTEX_SUMS[p] for p in rows) + VERTEX_SUMS[q])
    n_rows = sum(VERTEX_SUMS[q] for q in rows)
    parts = part_slices(m)
    block = BLOCK_TRIANGLES if len(parts) == 1 else THREADED_BLOCK_TRIANGLES
    lengths = "area" in rows and area == "voronoi"

    table = work.get("corner_table", (n_rows, 3, m)) if sum_part is None else None
    degenerate = []  # index arrays, appended by the parts' threads
    thin_bound = None if thin_rounding is None else thin_rounding * largest_magnitude(X)

    def part_values(p):
        part = parts[p]
        part_work = work.get_workspace(f"part{p}")
        block_work = part_work.get_workspace("block")
        if table is None:
            values = part_work.get("corner_values", (n_rows, 3, part.stop - part.start))
        for start in range(part.start, part.stop, block):
            stop = min(start + block, part.stop)
            if table is None:
                out = values[:, :, start - part.start:stop - part.start]
            else:  # straight into the table's rows
                out = table[:, :, start:stop]
            g = _triangle_geometry_soa(X, T[:, start:stop], block_work, lengths=lengths,
                                       thin_rounding=thin_rounding, thin_bound=thin_bound,
                                       normals="normal" in rows)
            thin = g.thin is not None and bool(g.thin.any())
            if not g.all_valid or thin:
                bad = np.logical_or(~g.valid, g.thin) if thin else ~g.valid
                degenerate.append(np.flatnonzero(bad) + start)
            if "cotan" in rows:
                _cotan_corner_values(g, out[rows["cotan"]], block_work.get("f", (3, stop - start)))
            if "area" in rows:
                out[rows["area"].start] = _corner_areas(g, area)
            if "angle" in rows:
                np.arctan2(g.raw_double_area, g.dot.T, out=out[rows["angle"].start])
            if "normal" in rows:
                r = rows["normal"].start
                for c in range(3):
                    face = np.multiply(g.normal.T[c], g.valid, out=block_work.get("face_normal", (stop - start,)))
                    out[r + c] = face  # the same value at each of the three corners
        return sum_part(p, values) if table is None else None

    per_part = map_parts(part_values, range(len(parts)))
    degenerate = np.sort(np.concatenate(degenerate)) if degenerate else np.zeros(0, dtype=np.int64)
    return (None if sum_part is None else per_part), rows, degenerate


def _corner_areas(g, area):
    """(3,m) each corner's share of its triangle's area (0 on degenerate triangles)."""
    if area == "barycentric":
        return np.broadcast_to(g.double_area / 6.0, (3, len(g.double_area)))
    cot, sq = g.cot.T, g.sq_len.T
    weighted = sq * cot  # Voronoi part at corner k: (|e_{k+1}|² cot_{k+1} + |e_{k+2}|² cot_{k+2}) / 8
    voronoi = (np.roll(weighted, -1, axis=0) + np.roll(weighted, -2, axis=0)) / 8.0
    obtuse_corner = g.dot.T < 0.0
    obtuse = obtuse_corner.any(axis=0)
    tri_area = 0.5 * g.double_area
    per_corner = np.where(obtuse, np.where(obtuse_corner, 0.5, 0.25) * tri_area, voronoi)
    per_corner[:, ~g.valid] = 0.0
    return per_corner


def cotan_laplacian_terms(V, triangles, geometry):
    """Unnormalized cotan sums per vertex.

    Returns ``(S (n,3), W (n,))`` with ``S(v) = Σ_i w_i (x_i - x)`` and
    ``W(v) = Σ_i w_i``, where ``w_i = cot α_i + cot β_i`` (one term on a
    boundary edge, all terms on a non-manifold edge).

    ``V: (n,3) float``, ``triangles: (m,3) int`` with indices below ``n``, ``geometry``: their
    :func:`triangle_geometry`, or None (computed here). ``ValueError`` for positions
    :func:`check_finite` refuses, an index outside the positions or another mesh's geometry.
    """
    V = check_finite(V)
    T = _checked_triangles(triangles, len(V))
    g = geometry
    if getattr(g, "edge_vectors", None) is None:
        g = _triangle_geometry_soa(np.ascontiguousarray(V.T), T, Workspace())
    else:
        _check_geometry(g, T.shape[1])
    S, W = _cotan_terms_soa(T, g, len(V), Workspace())
    return S.T, W


def laplace_beltrami(V, topology, area="barycentric", geometry=None):
    """Laplace–Beltrami operator ``L_B(v) = (1/2A) Σ_i w_i (x_i - x)``.

    ``V: (n,3) float64``. ``area`` is ``'barycentric'`` (reference) or
    ``'voronoi'``. ``geometry``: the :func:`triangle_geometry` of ``V`` and the topology's
    triangles, if the caller has it (``ValueError`` for one with another triangle count). Returns ``(L (n,3) float64, A (n,) float64, defined (n,) bool)``.
    Undefined (L = 0): fixed vertices (boundary, non-manifold, unused),
    vertices with zero area and vertices whose cotan weight sum is not
    positive. (Each valid triangle adds ``cot β + cot γ = sin α / (sin β sin γ) > 0``
    to the sum at its corner, so the last case only arises where the area is zero too.)
    """
    V = check_finite(V, topology)
    T = topology.corners_by_triangle_corner
    g = geometry
    n = len(V)
    if g is None:
        X = np.ascontiguousarray(np.asarray(V, dtype=np.float64).T)
        sums = vertex_sums(X, T, ("cotan", "area"), area, corner_parts=topology.corner_index_by_part)
        S, W = sums["cotan"]
        A = sums["area"]
    else:
        if getattr(g, "edge_vectors", None) is None:
            g = geometry_of(np.ascontiguousarray(V.T), topology)
        else:
            _check_geometry(g, T.shape[1], "the topology")
        A = _vertex_areas_soa(n, T, g, area)
        S, W = _cotan_terms_soa(T, g, n, Workspace())
    return _laplace_beltrami_from_sums(S, W, A, topology)


def _laplace_beltrami_from_sums(S, W, A, topology):
    """``(L (n,3), A, defined)`` of :func:`laplace_beltrami` from the sums ``S (3,n)``, ``W``, ``A``."""
    n = len(A)
    defined = (A > 0.0) & (W > 0.0) & ~topology.fixed_vertices
    L = np.empty((3, n))
    all_defined = defined.all()
    twice_area = 2.0 * A if all_defined else np.where(defined, 2.0 * A, 1.0)
    for c in range(3):
        np.divide(S[c], twice_area, out=L[c])  # plain, then masked: where= is several times slower
    if not all_defined:
        L[:, ~defined] = 0.0
    return L.T, A, defined

"""Mesh connectivity for the numerical core: triangles, edges, boundary, one-rings.

Built once per mesh and reused across smoothing iterations (smoothing moves
vertices, never connectivity). Pure numpy; no bpy.

Conventions
-----------
- ``n`` vertices, polygons given as Blender stores them: a flat array of
  corner vertex indices ``corner_verts: (c,) int`` and the polygon sizes
  ``face_sizes: (f,) int`` (polygon ``p`` owns corners
  ``offsets[p] : offsets[p] + face_sizes[p]``).
- Polygons are triangulated for cotan weights, angles and areas as fans
  from their first corner (a quad ``(0,1,2,3)`` becomes ``(0,1,2), (0,2,3)``),
  unless the caller passes a triangulation (``triangles=``). Blender's loop
  triangles are those fans for triangles and for most quads, but Blender
  splits a quad along ``1-3`` where ``0-2`` would fold it (concave or
  strongly bent quads), and n-gons by ear clipping: the Blender layer passes
  Blender's own triangles for such meshes, read at the start of each call.
- Edges are the polygons' own edges, never the triangulation's diagonals:
  the uniform Laplacian sees a quad's four neighbors, not five.
- A *boundary edge* has exactly one incident polygon; a *non-manifold edge*
  has three or more. Vertices on either are *fixed*: smoothing never moves
  them and their curvature is reported as undefined.
"""

from __future__ import annotations

import numbers
import operator
import threading

import numpy as np

from .parallel import part_slices

__all__ = ["MeshTopology", "check_count", "check_vertex_indices", "corner_index_by_part", "triangle_array"]


def check_count(value, name, minimum=0):
    """``value`` as an ``int`` ≥ ``minimum`` (an iteration or round count called ``name`` in the messages).

    ``TypeError`` for a bool or anything that is not an integer (``2.7`` is not read as 2, nor
    ``True`` as 1: :func:`operator.index`), ``ValueError`` for a count below ``minimum``.
    """
    shown = value.item() if isinstance(value, np.generic) else value  # (2.7, not np.float64(2.7))
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a whole number, not {shown!r}")
    try:
        count = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be a whole number, not {shown!r} ({type(value).__name__})") from None
    if count < minimum:
        raise ValueError(f"{name} must be {minimum} or more, not {count}")
    return count


def check_vertex_indices(indices, n, what):
    """``ValueError`` naming the first bad one unless every vertex index of ``indices`` (any
    shape) lies in ``0 .. n-1``; ``what`` says whose indices they are (``"a triangle"``)."""
    if np.size(indices):
        low, high = int(indices.min()), int(indices.max())
        if low < 0 or high >= n:
            raise ValueError(f"{what} refers to vertex {low if low < 0 else high:,}, outside the {n:,} "
                             f"vertices (indices 0 to {n - 1:,})")


def corner_index_by_part(T):
    """``T: (3,m)`` corners cut into :func:`.parallel.part_slices` parts, each flattened ``(3m_p,)``."""
    parts = part_slices(T.shape[1])
    if len(parts) == 1:
        return [np.ascontiguousarray(T).reshape(-1)]
    return [np.ascontiguousarray(T[:, part]).reshape(-1) for part in parts]


def _fan_triangles(corner_verts, face_sizes, offsets):
    """Triangulate polygons as fans from their first corner.

    Returns ``(triangles (m,3) int64, triangle_face (m,) int64)``. For
    triangles and convex, nearly flat quads this is Blender's loop triangulation.
    """
    if len(face_sizes) and face_sizes.min() == 3 and face_sizes.max() == 3:  # all triangles already
        return corner_verts.reshape(-1, 3), np.arange(len(face_sizes), dtype=np.int64)  # (a view of the corners)
    tris_per_face = np.maximum(face_sizes - 2, 0)
    triangle_face = np.repeat(np.arange(len(face_sizes), dtype=np.int64), tris_per_face)
    # k-th triangle of its face uses corners (0, k+1, k+2) of that face.
    first_tri = np.cumsum(tris_per_face) - tris_per_face
    k = np.arange(len(triangle_face), dtype=np.int64) - first_tri[triangle_face]
    base = offsets[triangle_face]
    triangles = np.stack(
        (corner_verts[base], corner_verts[base + k + 1], corner_verts[base + k + 2]), axis=1
    )
    return triangles.astype(np.int64, copy=False), triangle_face


#: Bits of an int64 a packed sort key may use (the sign bit stays clear).
_PACKED_BITS = 63
#: Up to 2^this many buckets are split off one pass each; more by a radix sort (0.1 s at 6.6M).
_COMPRESSED_BUCKET_BITS = 3
#: Keys with fewer descents than this per key are in the order of a generated mesh (one per
#: triangle: 0.25-0.34 on Blender's grids, spheres and subdivisions), where a stable argsort
#: runs along that order; a scan's scattered order has about 0.5.
_ORDERED_DESCENTS = 0.45


def _sort_edge_keys(low, high, key_bits):
    """``(keys, index)``: ``low << key_bits | high`` sorted, and where each came from (ascending
    among equal keys). ``low, high: (c,) int64`` vertex indices, ``low <= high``; both are reused.

    Sorting ``(key, index)`` packed in one int64 is several times faster than an argsort, but
    the two need ``2·key_bits + bits(c)`` bits: more than 63 from about 1M vertices (2^20).
    Then the keys are either argsorted (stable: fast when they come in a generated mesh's
    order) or, in a scattered order, split by their top bits into buckets in which what is
    left of the key fits with the index. At 1.2M vertices (7.2M keys): argsort 73-200 ms in
    Blender's orders, 0.26-0.88 s in scattered ones, where the buckets take 0.2 s.
    """
    c = len(low)
    index_bits = max(int(c).bit_length(), 1)
    index_mask = np.int64((1 << index_bits) - 1)
    keys = low
    keys <<= np.int64(key_bits)
    keys |= high
    out = high  # free now: the sorted keys are written into it
    bucket_bits = max(0, 2 * int(key_bits) + index_bits - _PACKED_BITS)
    if bucket_bits == 0:
        packed = keys
        packed <<= np.int64(index_bits)
        packed |= np.arange(c, dtype=np.int64)
        packed.sort()
        np.right_shift(packed, np.int64(index_bits), out=out)
        packed &= index_mask
        return out, packed
    step = max(1, c // (1 << 19))  # adjacent pairs sampled: a whole pass would cost 20 ms at 7M
    pairs = (c - 1 + step - 1) // step
    descents = np.count_nonzero(keys[1::step][:pairs] < keys[:-1:step][:pairs])
    if bucket_bits > min(16, int(key_bits)) or descents < _ORDERED_DESCENTS * pairs:
        order = np.argsort(keys, kind="stable")
        return np.take(keys, order, out=out), order
    top_shift = np.int64(2 * int(key_bits) - bucket_bits)
    bucket = (keys >> top_shift).astype(np.uint8 if bucket_bits <= 8 else np.uint16)
    bounds = np.cumsum(np.bincount(bucket, minlength=1 << bucket_bits)).tolist()
    packed = keys
    packed &= (np.int64(1) << top_shift) - 1
    packed <<= np.int64(index_bits)
    packed |= np.arange(c, dtype=np.int64)
    if bucket_bits <= _COMPRESSED_BUCKET_BITS:  # one pass per bucket
        whole, packed = packed, np.empty_like(packed)
        in_bucket = np.empty(c, dtype=bool)
        begin = 0
        for value, end in enumerate(bounds):
            np.equal(bucket, value, out=in_bucket)
            np.compress(in_bucket, whole, out=packed[begin:end])
            begin = end
        del whole
    else:
        packed = packed[np.argsort(bucket, kind="stable")]  # a radix sort of small integers
    begin = 0
    for value, end in enumerate(bounds):
        run = packed[begin:end]
        run.sort()
        np.right_shift(run, np.int64(index_bits), out=out[begin:end])
        out[begin:end] |= np.int64(value) << top_shift
        begin = end
    packed &= index_mask
    return out, packed


def _index_array(indices, what):
    """``indices`` as int64; ``ValueError`` for values that are not whole numbers (a float array
    of indices would otherwise be truncated silently), for booleans (a mask is no list of
    indices: True and False would be read as vertices 1 and 0) and for rows of different lengths.
    An array of Python objects is taken when they are all whole numbers (ints, or floats such as
    2.0, as in a float array)."""
    try:
        a = np.asarray(indices)
    except ValueError:  # (numpy's "inhomogeneous shape")
        raise ValueError(f"{what} must be an array of vertex indices, not rows of different lengths "
                         "(polygons of any sizes: MeshTopology.from_polygons)") from None
    if a.size and a.dtype.kind == "b":
        raise ValueError(f"{what} must hold whole vertex indices, not booleans (True and False would be read as "
                         "vertices 1 and 0; np.flatnonzero(mask) gives the indices of a mask)")
    if a.size and a.dtype.kind == "O":  # (Python objects: already element by element, never a hot path)
        for value in a.reshape(-1):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, numbers.Real)) or (
                    not isinstance(value, numbers.Integral) and not float(value).is_integer()):
                raise ValueError(f"{what} must hold whole vertex indices, not values like {value!r} "
                                 f"({type(value).__name__})")
        return np.array(a.tolist(), dtype=np.int64).reshape(a.shape)
    if a.size and a.dtype.kind not in "iu":
        flat = a.reshape(-1)
        bad = (flat != np.round(flat)) | ~np.isfinite(flat) if a.dtype.kind == "f" else np.ones(len(flat), bool)
        if bad.any():
            value = flat[np.argmax(bad)].item()  # (2.5, not np.float64(2.5))
            kind = "" if a.dtype.kind == "f" else f" (dtype {a.dtype})"
            raise ValueError(f"{what} must hold whole vertex indices, not values like {value!r}{kind}")
    return a.astype(np.int64, copy=False)


def triangle_array(triangles, hint=""):
    """``triangles`` as an ``(m,3)`` int64 index array (:func:`_index_array`'s checks; an empty
    one as ``(0,3)``); ``ValueError`` for another shape, its message ended by ``hint``."""
    T = _index_array(triangles, "triangles")
    if T.size == 0:
        T = T.reshape(0, 3)
    if T.ndim != 2 or T.shape[1] != 3:
        raise ValueError(f"triangles must have shape (m,3), not {T.shape}{hint}")
    return T


def _own(array, given, flat=True):
    """``array`` (int64, from ``given``) contiguous and not sharing memory with ``given``: the
    topology makes its tables read-only, and a caller editing its own array afterwards must not
    change them unseen (one copy, only when ``given`` was already int64)."""
    out = np.ascontiguousarray(array)
    if isinstance(given, np.ndarray) and np.shares_memory(out, given):
        out = out.copy()
    return out.reshape(-1) if flat else out


class MeshTopology:
    """Connectivity of a polygon mesh, with derived arrays computed on demand.

    Attributes (always present):
        n_vertices: int
        triangles: (m,3) int64, vertex indices of the triangulation
        triangle_face: (m,) int64, polygon each triangle came from
        triangles_are_corners: bool, triangle ``t`` is polygon corners ``3t..3t+2`` (all triangles)
        corner_verts: (c,) int64, face_sizes: (f,) int64, face_offsets: (f,) int64

    Derived (cached on first use): ``edges``, ``edge_face_count``,
    ``boundary_vertices``, ``nonmanifold_vertices``, ``fixed_vertices``,
    ``valence``, ``referenced_vertices``. Other modules keep their own tables of this
    connectivity with it too (:meth:`cached`, :meth:`remember`), so one topology object carries
    everything made for its mesh.
    """

    #: Whether per-vertex sums (curvature, one uniform Laplacian) gather on the cached plans of
    #: :mod:`.laplace` (built once, then faster) instead of ``np.bincount`` (nothing to build):
    #: fixed for a topology, so its results never depend on which tables earlier calls built (the
    #: two add a vertex's terms in other orders: the last bits of float64 differ). The Blender
    #: layer sets it on the meshes it keeps between operator calls; the numpy core's default
    #: spares a single call the fan walk the plans need (0.3 s and 300 MB at 1M vertices).
    sums_on_plans = False

    def __init__(self, n_vertices, corner_verts, face_sizes, triangles=None, triangle_face=None):
        self.n_vertices = check_count(n_vertices, "n_vertices")  # (42.9 was read as 42)
        self.corner_verts = _own(_index_array(corner_verts, "corner vertices"), corner_verts)
        self.face_sizes = _own(_index_array(face_sizes, "face sizes"), face_sizes)
        if np.any(self.face_sizes < 3):
            raise ValueError("every polygon needs at least 3 corners")
        if int(self.face_sizes.sum()) != len(self.corner_verts):
            raise ValueError(
                f"face sizes add up to {int(self.face_sizes.sum())} corners, "
                f"but {len(self.corner_verts)} corner vertices were given"
            )
        check_vertex_indices(self.corner_verts, self.n_vertices, "a polygon")
        self.face_offsets = np.cumsum(self.face_sizes) - self.face_sizes
        #: Triangle ``t``'s corners are polygon corners ``3t, 3t+1, 3t+2`` (an all-triangle mesh).
        self.triangles_are_corners = False
        if triangles is None:
            self.triangles, self.triangle_face = _fan_triangles(
                self.corner_verts, self.face_sizes, self.face_offsets
            )
            self.triangles_are_corners = len(self.triangles) * 3 == len(self.corner_verts)
        else:
            self.triangles = _own(triangle_array(triangles), triangles, flat=False)
            if triangle_face is None:
                raise ValueError("triangle_face is required with triangles")
            self.triangle_face = _own(_index_array(triangle_face, "triangle faces"), triangle_face)
            if len(self.triangle_face) != len(self.triangles):
                count = len(self.triangle_face)
                raise ValueError(f"triangle_face has {count:,} {'entry' if count == 1 else 'entries'} for "
                                 f"{len(self.triangles):,} triangles: it needs one polygon index per triangle")
            if len(self.triangle_face):
                low, high = int(self.triangle_face.min()), int(self.triangle_face.max())
                if low < 0 or high >= len(self.face_sizes):
                    raise ValueError(f"triangle_face refers to polygon {low if low < 0 else high:,}, but the polygons "
                                     f"are numbered 0 to {len(self.face_sizes) - 1:,}")
            check_vertex_indices(self.triangles, self.n_vertices, "a triangle")
        for table in (self.corner_verts, self.face_sizes, self.triangles, self.triangle_face, self.face_offsets):
            table.flags.writeable = False  # every cached table is derived from these
        self._cache = {}
        self._locks = {}
        self._locks_guard = threading.Lock()

    # -- constructors ------------------------------------------------------------------

    @classmethod
    def from_triangles(cls, n_vertices, triangles):
        """Topology of a pure triangle mesh. ``triangles: (m,3) int`` (``ValueError`` otherwise:
        quads go through :meth:`from_polygons`)."""
        triangles = triangle_array(triangles, " (polygons of other sizes: MeshTopology.from_polygons)")
        return cls(n_vertices, triangles.reshape(-1), np.full(len(triangles), 3, dtype=np.int64))

    @classmethod
    def from_polygons(cls, n_vertices, polygons):
        """Topology from vertex-index sequences (any sizes; a list, or any iterable, e.g. a generator),
        fanned from each polygon's first corner (a concave quad or n-gon needs its own ``triangles=``,
        see the module notes)."""
        if not isinstance(polygons, (list, tuple, np.ndarray)):
            try:
                polygons = list(polygons)
            except TypeError:
                raise TypeError("polygons must be an iterable of vertex-index sequences, one per polygon "
                                f"(e.g. [[0, 1, 2, 3], [3, 2, 4]]), not {type(polygons).__name__}") from None
        try:
            sizes = np.fromiter((len(p) for p in polygons), dtype=np.int64, count=len(polygons))
        except TypeError:
            kind = next(type(p).__name__ for p in polygons if not hasattr(p, "__len__"))
            raise TypeError("polygons must be an iterable of vertex-index sequences, one per polygon "
                            f"(e.g. [[0, 1, 2, 3], [3, 2, 4]]), not of {kind} (a flat list of indices? "
                            "MeshTopology(n, corners, face_sizes) takes those)") from None
        corners = (
            np.concatenate([_index_array(p, "polygons").reshape(-1) for p in polygons])
            if len(polygons)
            else np.zeros(0, dtype=np.int64)
        )
        return cls(n_vertices, corners, sizes)

    # -- sizes -------------------------------------------------------------------------

    @property
    def n_faces(self):
        return len(self.face_sizes)

    @property
    def n_triangles(self):
        return len(self.triangles)

    def held_bytes(self):
        """Bytes of the numpy arrays this topology holds, its cached tables included.

        Each buffer counts once, however many views of it are kept.
        """
        seen_objects, seen_buffers = {id(self)}, set()
        total = 0
        stack = [self.__dict__]
        while stack:
            item = stack.pop()
            if isinstance(item, np.ndarray):
                base = item
                while isinstance(base.base, np.ndarray):
                    base = base.base
                if id(base) not in seen_buffers:
                    seen_buffers.add(id(base))
                    total += base.nbytes
                continue
            if id(item) in seen_objects:
                continue
            seen_objects.add(id(item))
            if isinstance(item, dict):
                stack.extend(item.values())
            elif isinstance(item, (list, tuple)):
                stack.extend(item)
            elif hasattr(item, "__dict__"):  # the cached tables' own classes (plans, walks)
                stack.append(vars(item))
        return total

    # -- tables kept with the topology ----------------------------------------------------
    #
    # Everything derived from the connectivity is kept here, under a name, so that the tables
    # live as long as the topology, and the memory budget of the Blender layer
    # (``held_bytes``) sees and can drop them. Most modules prefix theirs ``lapis_<module>_``.

    def cached(self, key, build):
        """The table ``key``, made by ``build()`` on first use and kept. Thread-safe: when two
        threads ask for the same table (:func:`.parallel.run_concurrently` preparing a new mesh),
        one builds, the other waits."""
        try:
            return self._cache[key]
        except KeyError:
            pass
        with self._locks_guard:
            lock = self._locks.setdefault(key, threading.RLock())
        with lock:
            if key not in self._cache:
                self._cache[key] = build()
        return self._cache[key]

    def has_table(self, key):
        """Whether the table ``key`` is built (and kept)."""
        return key in self._cache

    def forget_table(self, key):
        """Drop the kept table ``key`` (one that only served to build others): it is built
        again if asked for. Returns whether it was there."""
        return self._cache.pop(key, None) is not None

    def table_names(self):
        """The names of the tables kept now (a tuple, in the order they were made)."""
        return tuple(self._cache)

    def recalled(self, key):
        """What is kept under ``key`` (by :meth:`remember` or :meth:`cached`), or None. For
        :meth:`remember`'s answers that depend on the positions too, the caller keeps the
        positions with them and compares."""
        return self._cache.get(key)

    def remember(self, key, value):
        """Keep ``value`` under ``key``, replacing what was there (see :meth:`recalled`)."""
        self._cache[key] = value

    # -- edges and their incidence ----------------------------------------------------

    @property
    def next_corner(self):
        """(c,) int64: the corner after each corner in its polygon (the last wraps to the first)."""

        def build():
            nxt = np.arange(1, len(self.corner_verts) + 1, dtype=np.int64)
            if len(nxt):
                nxt[self.face_offsets + self.face_sizes - 1] = self.face_offsets
            return nxt

        return self.cached("next_corner", build)

    @property
    def _edge_key_bits(self):
        """Bits of a vertex index in an edge key (shifts and masks: no slow integer division)."""
        return max(int(self.n_vertices - 1).bit_length(), 1)

    @property
    def half_edges_by_edge(self):
        """Polygon half-edges sorted by undirected edge: ``(keys (c,), corner (c,))`` int64.

        Half-edge ``h`` leaves corner ``corner[h]`` for the next corner of its polygon;
        ``keys[h] = min(a,b) << B | max(a,b)`` (``B`` = :attr:`_edge_key_bits`) names its
        undirected edge ``{a, b}`` and is sorted; half-edges of one edge are in corner order.
        One sort serves the edge table and the manifold checks (:mod:`.manifold`).
        Zero-length half-edges (a polygon repeating a vertex) are included.
        """

        def build():
            a = self.corner_verts
            b = a[self.next_corner]
            # In place where possible: each fresh 48 MB array costs page faults at 1M vertices.
            low = np.minimum(a, b)
            np.maximum(a, b, out=b)
            return _sort_edge_keys(low, b, self._edge_key_bits)

        return self.cached("half_edges_by_edge", build)

    def _edge_tables(self):
        keys, _ = self.half_edges_by_edge
        if len(keys) == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
        first = np.empty(len(keys), dtype=bool)
        first[0] = True
        np.not_equal(keys[1:], keys[:-1], out=first[1:])
        starts = np.flatnonzero(first)
        counts = np.diff(np.append(starts, len(keys)))
        unique_keys = keys[starts]
        bits = np.int64(self._edge_key_bits)
        edges = np.empty((len(unique_keys), 2), dtype=np.int64)
        np.right_shift(unique_keys, bits, out=edges[:, 0])
        np.bitwise_and(unique_keys, (np.int64(1) << bits) - 1, out=edges[:, 1])
        # Polygons with a repeated vertex produce zero-length "edges" (a, a): drop them.
        keep = edges[:, 0] != edges[:, 1]
        if keep.all():  # the usual case: no 48 MB copy at 1M vertices
            return edges, counts
        return edges[keep], counts[keep]

    @property
    def edges(self):
        """(e,2) int64 unique undirected polygon edges, ``edges[:,0] < edges[:,1]``."""
        return self.cached("edges", self._edge_tables)[0]

    @property
    def edge_face_count(self):
        """(e,) int64 number of polygons using each edge (1 = boundary, ≥3 = non-manifold)."""
        return self.cached("edges", self._edge_tables)[1]

    @property
    def is_closed(self):
        """True when the mesh has polygons and every edge has exactly two (no boundary, no
        non-manifold edge)."""
        return self.cached("closed", lambda: bool(self.n_faces and (self.edge_face_count == 2).all()))

    def _vertices_on_edges(self, edge_mask):
        marked = np.zeros(self.n_vertices, dtype=bool)
        marked[self.edges[edge_mask].reshape(-1)] = True
        return marked

    @property
    def boundary_vertices(self):
        """(n,) bool: vertex lies on an edge with exactly one polygon."""
        return self.cached("boundary", lambda: self._vertices_on_edges(self.edge_face_count == 1))

    @property
    def nonmanifold_vertices(self):
        """(n,) bool: vertex lies on an edge with three or more polygons."""
        return self.cached("nonmanifold", lambda: self._vertices_on_edges(self.edge_face_count >= 3))

    @property
    def referenced_vertices(self):
        """(n,) bool: vertex is a corner of at least one polygon."""

        def build():
            used = np.zeros(self.n_vertices, dtype=bool)
            used[self.corner_verts] = True
            return used

        return self.cached("referenced", build)

    @property
    def fixed_vertices(self):
        """(n,) bool: never moved by smoothing, no curvature value.

        Boundary and non-manifold vertices, and vertices no polygon uses.
        """
        return self.cached(
            "fixed",
            lambda: self.boundary_vertices | self.nonmanifold_vertices | ~self.referenced_vertices,
        )

    @property
    def valence(self):
        """(n,) int64 number of distinct edge neighbors (polygon edges only)."""

        def build():
            e = self.edges
            return np.bincount(e.reshape(-1), minlength=self.n_vertices).astype(np.int64)

        return self.cached("valence", build)

    @property
    def directed_edges(self):
        """``(target, source)``: (2e,) int64 each, every edge in both directions.

        The uniform Laplacian's neighbor sums gather ``x[source]`` and add it into ``target``.
        (Sorting by target was measured: no faster for ``np.bincount``, and the sort costs.)
        """

        def build():
            e = self.edges
            return np.concatenate((e[:, 0], e[:, 1])), np.concatenate((e[:, 1], e[:, 0]))

        return self.cached("directed_edges", build)

    @property
    def corners_by_triangle_corner(self):
        """(3,m) int64 contiguous: ``[k, t]`` is the vertex at corner ``k`` of triangle ``t``."""
        return self.cached("triangles_soa", lambda: np.ascontiguousarray(self.triangles.T))

    @property
    def corner_index_by_part(self):
        """The corner vertices of :func:`.parallel.part_slices` parts of the triangles, each flat
        and contiguous: a list of ``(3m_p,) int64`` (what the threaded kernels sum into)."""
        T = self.corners_by_triangle_corner
        key = ("corner_index_by_part", len(part_slices(T.shape[1])))  # parts depend on a setting
        return self.cached(key, lambda: corner_index_by_part(T))

    def summary(self):
        """Counts a user may want to see: a dict of plain ints."""
        return {
            "vertices": self.n_vertices,
            "faces": self.n_faces,
            "triangles": self.n_triangles,
            "edges": len(self.edges),
            "boundary_vertices": int(self.boundary_vertices.sum()),
            "nonmanifold_vertices": int(self.nonmanifold_vertices.sum()),
            "unreferenced_vertices": int((~self.referenced_vertices).sum()),
        }

"""Move mesh data between Blender and numpy arrays, fast.

Object Mode uses ``foreach_get``/``foreach_set`` on attribute arrays (the
internal ``position``/``.corner_vert`` attributes when present, with the
documented ``vertices``/``loops`` paths as fallback). Edit Mode reads
through ``update_from_editmode`` and a short-lived copy of the synced mesh
(its arrays are shared, not copied, and read like Object Mode's), and writes
through BMesh, so the change is visible without leaving Edit Mode and lands
on the edit-mesh undo stack.

Positions are stored by Blender as float32 and computed on in float64;
vertices Lapis does not move are written back bit-exactly.
"""

from __future__ import annotations

import contextlib
import zlib
from dataclasses import dataclass

import bmesh
import bpy
import numpy as np

from ..core.fans import forget_fans
from ..core.manifold import RobustTopology
from ..core.memory import return_freed_memory
from ..core.symmetry import mirror_partners
from ..core.topology import MeshTopology

__all__ = ["MeshData", "forget_topologies", "read_mesh", "read_point_attributes", "trim_kept_topologies",
           "write_positions", "write_point_values", "write_point_colors", "remove_point_attribute",
           "note_values_computed", "stale_values", "positions_fingerprint", "values_records",
           "restore_values_records", "read_positions", "read_vertex_group", "forget_deleted_meshes",
           "VALUE_ATTRIBUTES", "LAPIS_COLORS", "VALUES_POSITIONS", "x_mirror_pairs", "mirrored"]


@dataclass
class MeshData:
    """One mesh as arrays. ``positions: (n,3) float64``, ``selected: (n,) bool``."""

    object: object
    mesh: object
    positions: np.ndarray
    topology: MeshTopology
    selected: np.ndarray
    edit_mode: bool
    #: The shape key whose positions these are, when not the basis (Edit Mode shows and edits the
    #: active key); None for the basis or a mesh without shape keys.
    shape_key: object = None
    #: ``(basis, {key name: positions})`` as float32 when first written (Object Mode with shape
    #: keys): later writes (live enhancement) move the relative keys from these, so putting the
    #: first positions back restores every key bit for bit.
    shape_origins: tuple = None
    #: The positions are the evaluated mesh's (modifiers applied), not the base mesh's.
    evaluated: bool = False
    #: Set by a write: whether any vertex moved.
    moved: bool = False
    #: ``positions`` as read, (n,3) float32 (None for an evaluated mesh or a shape key): what
    #: :func:`note_values_computed` fingerprints without converting back (5 vs 14 ms at 1M).
    stored_positions: np.ndarray = None
    #: Edit Mode with Mesh Symmetry X on when read: ``(selected, flagged)``, the selection as read
    #: (``selected`` may be narrowed later, to what a mask lets move) and the vertices' select
    #: flags, hidden ones included, which X Mirror pairs by.
    mirror_selection: tuple = None
    #: :func:`x_mirror_pairs` once asked (False: none), kept for the rest of the call or session.
    mirror_pairs: object = None
    #: Set by a write: how many X Mirror partners moved.
    mirror_followed: int = 0
    #: :func:`positions_fingerprint` of the positions read, once asked for.
    fingerprint: str = None

    @property
    def n_vertices(self):
        return len(self.positions)


def _foreach_get(collection, prop, dtype, count):
    buffer = np.empty(count, dtype=dtype)
    collection.foreach_get(prop, buffer)
    return buffer


def read_positions(mesh):
    """(n,3) float64 vertex positions of an Object-Mode mesh."""
    return _stored_positions(mesh).astype(np.float64)


def _stored_positions(mesh):
    """(n,3) float32 vertex positions of an Object-Mode mesh, as Blender stores them."""
    n = len(mesh.vertices)
    attr = mesh.attributes.get("position")
    if attr is not None and attr.data_type == "FLOAT_VECTOR" and len(attr.data) == n:
        flat = _foreach_get(attr.data, "vector", np.float32, 3 * n)
    else:
        flat = _foreach_get(mesh.vertices, "co", np.float32, 3 * n)
    return flat.reshape(n, 3)


def _read_corner_verts(mesh):
    count = len(mesh.loops)
    attr = mesh.attributes.get(".corner_vert")
    if attr is not None and attr.data_type == "INT" and len(attr.data) == count:
        return _foreach_get(attr.data, "value", np.int32, count)
    return _foreach_get(mesh.loops, "vertex_index", np.int32, count)


def _read_edge_verts(mesh):
    """(E,2) int32: each edge's two vertices."""
    count = len(mesh.edges)
    attr = mesh.attributes.get(".edge_verts")
    if attr is not None and attr.data_type == "INT32_2D" and len(attr.data) == count:
        return _foreach_get(attr.data, "value", np.int32, 2 * count).reshape(count, 2)
    return _foreach_get(mesh.edges, "vertices", np.int32, 2 * count).reshape(count, 2)


def _keeps_vertex_order(base, evaluated, positions):
    """Whether the evaluated mesh's vertex ``i`` is still the base mesh's vertex ``i`` (as many
    vertices in both; ``positions``: the evaluated ones, (n,3); vertices on no edge aside, which get
    no value anyway). Deforming modifiers keep the
    edge table (5-7 ms to read and compare at 1M), Triangulate keeps it and adds diagonals after it,
    modifiers that only take faces or edges away keep the positions. Anything else is taken for
    a renumbering (Build's random order, a Sort Elements node): whether every base edge is still
    an edge there cannot tell, since a grid read backwards, a ring turned or a cube mirrored has
    the same edges under other numbers."""
    a, b = _read_edge_verts(base), _read_edge_verts(evaluated)
    if len(b) >= len(a) and np.array_equal(a, b[:len(a)]):
        return True
    return bool(np.array_equal(_stored_positions(base), positions.astype(np.float32)))


def _read_face_sizes(mesh, corner_count):
    """``(sizes (f,), triangle_face (t,))``: the polygon sizes and Blender's loop triangles'
    polygons (:func:`_loop_triangle_owners`), or ``(None, None)`` when there are three corners
    per polygon: an all-triangle mesh if valid (see :func:`_all_triangles`).

    Counted from Blender's loop triangles (a polygon of ``s`` corners has ``s - 2``): reading
    the sizes themselves costs 54 ms per 1M polygons, the triangles' owners 13-23 ms. Only an
    invalid mesh, with a polygon of fewer than 2 corners, has its sizes read instead.
    """
    n_faces = len(mesh.polygons)
    if corner_count == 3 * n_faces:
        return None, None
    triangle_face = _loop_triangle_owners(mesh)
    sizes = np.bincount(triangle_face, minlength=n_faces) + 2
    if int(sizes.sum()) != corner_count:
        sizes = _foreach_get(mesh.polygons, "loop_total", np.int32, n_faces)
    return sizes, triangle_face


def _loop_triangle_owners(mesh):
    """(t,) int32: the polygon of each of Blender's loop triangles, in Blender's order."""
    mesh.calc_loop_triangles()
    return _foreach_get(mesh.loop_triangle_polygons, "value", np.int32, len(mesh.loop_triangles))


def _all_triangles(mesh):
    """True when every polygon is a triangle, given three corners per polygon on average: then
    each polygon has exactly one loop triangle (an invalid mesh with, say, a 2-gon and a quad
    has not). 15 ms at 2M polygons, where reading their sizes costs 0.1 s."""
    owners = _loop_triangle_owners(mesh)
    return len(owners) == len(mesh.polygons) and bool(np.array_equal(owners, np.arange(len(owners), dtype=np.int32)))


# Topologies of recently seen meshes, checked against the current arrays before reuse:
# repeated operator calls (redo, slider drags, batch pipelines) skip rebuilding connectivity.
_topology_cache = {}
#: Besides the mesh in use, keep at most this much of other meshes' connectivity (a 1M-vertex
#: mesh's is about 0.7 GB with every operator's tables, 0.55 GB without its fan walk): two to four such meshes, or
#: hundreds of small ones ...
_TOPOLOGY_CACHE_BYTES = 2 << 30
#: ... but no more than this many meshes (100 selected 2.5k-vertex objects: a repeated uniform
#: smoothing 0.45 -> 0.18 s, curvature 0.37 -> 0.07 s once they all fit).
_TOPOLOGY_CACHE_SIZE = 256


def forget_topologies():
    """Drop the connectivity kept for recently seen meshes (a new file, Lapis disabled) and give
    its memory back to the system: the next call on a mesh builds it again."""
    _topology_cache.clear()
    return_freed_memory()


def _mesh_pointer(key):
    return key[1] if isinstance(key, tuple) else key


def forget_deleted_meshes():
    """Drop what is kept for meshes no longer in ``bpy.data``, or left there without users
    (Delete leaves an object's mesh as an orphan until the file is saved and opened again): once
    per operator call, and when Lapis is idle. (A freed mesh's pointer may come back for a new
    mesh: entries are checked against the mesh's arrays before reuse anyway.)"""
    if not _topology_cache:
        return
    alive = {mesh.as_pointer() for mesh in bpy.data.meshes if mesh.users > 0}
    for key in [k for k in _topology_cache if _mesh_pointer(k) not in alive]:
        del _topology_cache[key]


def _keep_topology(key, topology):
    """Remember ``topology`` as the newest entry (see :func:`trim_kept_topologies`)."""
    _topology_cache.pop(key, None)
    _topology_cache[key] = topology
    trim_kept_topologies()


def _held_bytes(topology):
    """``topology.held_bytes()``, remembered until its tables change (walking every kept
    topology's arrays at each new mesh would cost a multi-object call time quadratic in its
    number of objects). Not their count: tables are dropped too (:func:`trim_kept_topologies`);
    and an entry replaced under the same name (the curvature sums, signed after unsigned) counts."""
    tables = tuple((name, id(topology.recalled(name))) for name in topology.table_names())
    memo = getattr(topology, "_lapis_held", None)
    if memo is None or memo[0] != tables:
        memo = topology._lapis_held = (tables, topology.held_bytes())
    return memo[1]


def trim_kept_topologies():
    """While there are more than :data:`_TOPOLOGY_CACHE_SIZE` kept topologies, or those besides
    the newest hold more than :data:`_TOPOLOGY_CACHE_BYTES`: first drop the oldest ones' tables
    that only serve to build others (:func:`~..core.fans.forget_fans`, made again if needed),
    then the oldest topologies. The newest loses those tables too when it alone holds more. Run
    when a mesh is added, and after an operator has built its tables (they are most of the memory)."""
    while len(_topology_cache) > _TOPOLOGY_CACHE_SIZE:
        _topology_cache.pop(next(iter(_topology_cache)))
    others = list(_topology_cache.values())[:-1]
    sizes = [_held_bytes(t) for t in others]
    while sum(sizes) > _TOPOLOGY_CACHE_BYTES:
        for i, topology in enumerate(others):
            if forget_fans(topology):
                sizes[i] = _held_bytes(topology)
                break
        else:
            _topology_cache.pop(next(iter(_topology_cache)))
            others.pop(0)
            sizes.pop(0)
    # The mesh in use is kept whatever its size, but not more of it than needed (a scan of
    # several million vertices).
    if _topology_cache:
        newest = next(reversed(_topology_cache.values()))
        if _held_bytes(newest) > _TOPOLOGY_CACHE_BYTES:
            forget_fans(newest)


#: Quads per block of :func:`_quads_blender_flips`: its scratch rows stay in the CPU cache.
_QUAD_BLOCK = 32768


def _quads_blender_flips(positions, corner_verts, face_sizes):
    """True when a quad may be one Blender splits along its 1-3 diagonal instead of 0-2.

    Blender's loop triangles split a quad ``(0,1,2,3)`` into ``(0,1,2), (0,2,3)``
    unless ``is_quad_flip_v3_first_third_fast`` finds the first-third diagonal
    outside the quad (a concave quad: then ``(0,1,3), (1,2,3)``; seen in 4.2 and 5.3).
    The test is repeated here in float64 with a margin, so any quad near the
    decision makes the caller take Blender's own triangles: with ``a = p1 - p0``,
    ``b = p3 - p0``, ``d = p2 - p0``, a quad may flip unless
    ``(a × d)·(b × d) ≤ -1e-6 |a × d| |b × d|`` (p1 and p3 clearly on opposite sides of 0-2).

    Every call on a quad mesh runs this (smoothing can make a quad concave), so it works on
    coordinate rows block by block and stops at the first quad that may flip: at 1M quads
    0.28 s with whole-array ``np.cross`` and ``einsum``, now 0.08 s.
    """
    quads = np.flatnonzero(face_sizes == 4)
    if len(quads) == 0:
        return False
    first_corner = (np.cumsum(face_sizes) - face_sizes)[quads]
    X = np.ascontiguousarray(positions.T)
    for start in range(0, len(first_corner), _QUAD_BLOCK):
        c = first_corner[start:start + _QUAD_BLOCK]
        p0, p1, p2, p3 = (np.take(X, corner_verts[c + k], axis=1) for k in range(4))  # (3,q) each
        d = p2 - p0
        a = p1 - p0
        b = p3 - p0
        cross_a = np.empty_like(d)
        cross_b = np.empty_like(d)
        for axis in range(3):
            u, v = (axis + 1) % 3, (axis + 2) % 3
            cross_a[axis] = a[u] * d[v] - a[v] * d[u]
            cross_b[axis] = b[u] * d[v] - b[v] * d[u]
        dot = cross_a[0] * cross_b[0] + cross_a[1] * cross_b[1] + cross_a[2] * cross_b[2]
        norms = ((cross_a[0] * cross_a[0] + cross_a[1] * cross_a[1] + cross_a[2] * cross_a[2])
                 * (cross_b[0] * cross_b[0] + cross_b[1] * cross_b[1] + cross_b[2] * cross_b[2]))
        if (dot > -1e-6 * np.sqrt(norms)).any():
            return True
    return False


def _blender_triangles(mesh, corner_verts, triangle_face):
    """Blender's loop triangles as ``(t,3)`` int32 vertices, given their polygons
    ``triangle_face`` (:func:`_loop_triangle_owners`, which computed them).

    Read as corners and looked up in ``corner_verts``, the polygons from
    ``loop_triangle_polygons``: at 2M triangles 0.21-0.24 s instead of 0.37-0.48 s for the
    triangles' ``vertices`` and ``polygon_index``, which Blender gives element by element.
    """
    m = len(triangle_face)
    corners = _foreach_get(mesh.loop_triangles, "loops", np.int32, 3 * m)
    return np.take(corner_verts, corners).reshape(m, 3)


def _topology(mesh, n_vertices, positions, owner, key=None):
    """The topology of ``mesh``, reused from the cache (under ``key``, by default the mesh's
    own pointer) when its polygons are unchanged. ``owner``: the object's name, for messages.

    With three corners per polygon the corners alone decide (all triangles, for a valid mesh):
    a script that re-sizes polygons over the same corners, which only an invalid mesh can (a
    2-gon beside a quad), is not noticed until the cache lets the topology go."""
    corner_verts = _read_corner_verts(mesh)
    face_sizes, triangle_face = _read_face_sizes(mesh, len(corner_verts))
    triangles = None
    if face_sizes is not None and len(face_sizes) and (
        face_sizes.max() > 4 or _quads_blender_flips(positions, corner_verts, face_sizes)
    ):
        # Fans match Blender for triangles and convex quads only; n-gons and concave quads use
        # Blender's own triangulation, which follows the geometry, so it is read every time.
        triangles = _blender_triangles(mesh, corner_verts, triangle_face)
    else:
        triangle_face = None  # the topology makes its own fans
    key = mesh.as_pointer() if key is None else key
    cached = _topology_cache.get(key)
    if (
        cached is not None
        and cached.n_vertices == n_vertices
        # All triangles on both: equal corner arrays say the rest (no 2M-entry sizes compared).
        and cached.all_triangles == (face_sizes is None)
        and (face_sizes is None or np.array_equal(cached.face_sizes, face_sizes))
        and np.array_equal(cached.corners_as_read, corner_verts)
        and (triangles is None) == (not getattr(cached, "blender_triangles", False))
        and (triangles is None or np.array_equal(cached.triangles, triangles))
    ):
        _topology_cache[key] = _topology_cache.pop(key)  # the newest again: dropped last
        return cached
    # RobustTopology: bow-tie vertices count as fixed, like vertices on non-manifold edges.
    all_triangles = face_sizes is None and _all_triangles(mesh)
    if all_triangles:
        face_sizes = np.full(len(corner_verts) // 3, 3, dtype=np.int64)
    elif face_sizes is None:  # an invalid mesh: its real sizes, which the topology refuses
        face_sizes = _foreach_get(mesh.polygons, "loop_total", np.int32, len(mesh.polygons))
    try:
        topology = RobustTopology(n_vertices, corner_verts, face_sizes, triangles, triangle_face)
    except ValueError as error:  # only a mesh Blender's own checks would reject
        raise ValueError(f"'{owner}' is not a valid mesh: {error} (Blender's mesh.validate() "
                         "repairs it; Lapis left it unchanged)") from None
    topology.sums_on_plans = True  # (kept between calls, and the operators build the plans)
    topology.blender_triangles = triangles is not None
    topology.all_triangles = all_triangles
    # The corners as Blender gave them (int32), for the next call's check: comparing like with like
    # takes 2 of the 6.5 ms against the topology's int64 copy at 1M (for 24 MB kept).
    topology.corners_as_read = corner_verts
    _keep_topology(key, topology)
    return topology


def _copy_mesh(mesh):
    return mesh.copy()


@contextlib.contextmanager
def _synced_copy(mesh):
    """An Object-Mode copy of an Edit-Mode mesh just synced (``Object.update_from_editmode``),
    or None where Blender does not allow new data (the caller then reads the mesh itself).

    Why: in Edit Mode a mesh's attributes are its edit mesh's, which Python reads element by
    element; a copy's are plain arrays, shared with the mesh rather than copied (Blender's
    implicit sharing), read with one ``foreach_get`` each. At 1M vertices: 10 ms for the copy
    and its reads against 0.4 s (corners 0.31 s, selection 0.06 s). The copy is removed again.
    """
    try:
        copy = _copy_mesh(mesh)
    except (AttributeError, RuntimeError):  # "Writing to ID classes in this context is not allowed"
        yield None
        return
    try:
        yield copy
    finally:
        bpy.data.meshes.remove(copy)


def read_synced_positions(mesh):
    """(n,3) float64 positions of a mesh in Edit Mode just synced (``update_from_editmode``),
    through a copy where Blender allows one (its arrays read at once); else of ``mesh`` itself."""
    with _synced_copy(mesh) as synced:
        return read_positions(mesh if synced is None else synced)


def _read_selection(mesh, n):
    """(n,) bool: the vertices selected and not hidden, of an Object-Mode mesh (none selected
    when the layer is absent). Blender's own tools leave hidden vertices alone even when a script
    left them flagged selected."""
    selected = _read_point_flag(mesh, ".select_vert", "select", n)
    hidden = _read_point_flag(mesh, ".hide_vert", "hide", n)
    if hidden.any():
        selected &= ~hidden
    return selected


def _read_point_flag(mesh, name, vertex_property, n):
    """(n,) bool vertex flag: attribute ``name`` in one read, else the vertices' ``vertex_property``
    (an edit mesh read without a synced copy has its flags there only)."""
    attr = mesh.attributes.get(name)
    if attr is not None and attr.data_type == "BOOLEAN" and attr.domain == "POINT" and len(attr.data) == n:
        return _foreach_get(attr.data, "value", bool, n)
    return _foreach_get(mesh.vertices, vertex_property, bool, n)


def _mirror_selection(mesh, source, selected, n):
    """:attr:`MeshData.mirror_selection` of Edit-Mode ``mesh`` (None with Mesh Symmetry X off),
    its flags read from ``source`` (``mesh`` or its synced copy)."""
    if not getattr(mesh, "use_mirror_x", False):
        return None
    return selected.copy(), _read_point_flag(source, ".select_vert", "select", n)


def _apply_or_leave_out_modifiers():
    """What to do when the evaluated mesh cannot be read onto the base mesh (With Modifiers)."""
    from ..operators.common import directions  # (it imports this module)

    return directions("apply them first, or untick With Modifiers",
                      "apply them first (bpy.ops.object.modifier_apply), or call with use_evaluated=False")


def read_mesh(obj, depsgraph=None):
    """Arrays of ``obj``'s base mesh (modifiers not applied; the basis shape, or in Edit Mode the
    shape key Edit Mode shows when it is not the basis).

    In Edit Mode the edit mesh is synced first, and ``selected`` is the
    vertex selection; in Object Mode every vertex counts as selected.
    With ``depsgraph`` the evaluated mesh (modifiers applied) is read
    instead; results are still written to the base mesh, so the two must
    have the same vertices (``ValueError`` otherwise).
    """
    mesh = obj.data
    edit_mode = obj.mode == "EDIT"
    if edit_mode:
        obj.update_from_editmode()
    n = len(mesh.vertices)
    if depsgraph is not None:
        evaluated = obj.evaluated_get(depsgraph)
        source = evaluated.to_mesh()
        try:
            if len(source.vertices) != n:
                raise ValueError(
                    f"'{obj.name}': its modifiers change the vertex count ({n:,} to "
                    f"{len(source.vertices):,}); {_apply_or_leave_out_modifiers()}"
                )
            positions = read_positions(source)
            if not _keeps_vertex_order(mesh, source, positions):
                raise ValueError(
                    f"'{obj.name}': its modifiers renumber the vertices, or move them and change the edges "
                    "(e.g. Build's random order, a Sort Elements node), so Lapis cannot tell which value belongs "
                    f"to which vertex; {_apply_or_leave_out_modifiers()}"
                )
            # Kept under the base mesh (the evaluated one is new at every call: each call added an
            # entry, 168 MB at 300k vertices, until the cache's cap), apart from its own topology.
            topology = _topology(source, n, positions, obj.name, key=("evaluated", mesh.as_pointer()))
            selected = _read_selection(mesh, n) if edit_mode else np.ones(n, dtype=bool)
            mirror_selection = _mirror_selection(mesh, mesh, selected, n) if edit_mode else None
        finally:
            evaluated.to_mesh_clear()
    elif edit_mode:
        shape_key = _edited_shape_key(obj)
        with _synced_copy(mesh) as synced:
            source = mesh if synced is None else synced  # the synced mesh reads slowly, but right
            stored = _stored_positions(source) if shape_key is None else None
            positions = stored.astype(np.float64) if shape_key is None else _read_shape_key(shape_key, n)
            topology = _topology(source, n, positions, obj.name, key=mesh.as_pointer())
            selected = _read_selection(source, n)
            mirror_selection = _mirror_selection(mesh, source, selected, n)
        return MeshData(obj, mesh, positions, topology, selected, edit_mode, shape_key, stored_positions=stored,
                        mirror_selection=mirror_selection)
    else:
        stored = _stored_positions(mesh)
        positions = stored.astype(np.float64)
        topology = _topology(mesh, n, positions, obj.name)
        selected = np.ones(n, dtype=bool)
        return MeshData(obj, mesh, positions, topology, selected, edit_mode, stored_positions=stored)
    return MeshData(obj, mesh, positions, topology, selected, edit_mode, evaluated=True,
                    mirror_selection=mirror_selection)


#: Mesh custom property: per Lapis value attribute, the fingerprint of the positions it was
#: computed at (hidden in Blender's UI by its leading underscore).
VALUES_POSITIONS = "_lapis_values_positions"


def positions_fingerprint(positions):
    """A hex string that changes when any coordinate of ``positions: (n,3)`` (as float32, as
    Blender stores them) or their count does: CRC-32, 5 ms at 1M vertices. It depends on the
    vertex order too: values of a mesh whose vertices were re-sorted since count as stale."""
    stored = np.ascontiguousarray(positions, dtype=np.float32)
    return f"{len(stored):x}-{zlib.crc32(stored):08x}"


def note_values_computed(data, names, positions=None):
    """Remember that the values ``names`` on ``data``'s mesh were computed at ``positions``
    (default: the positions read). Where those are not the base mesh's (modifiers applied, an
    edited shape key) Export finds them different from what it writes, and says so."""
    mesh = data.mesh
    if positions is not None:
        fingerprint = positions_fingerprint(positions)
    else:  # (once per read: principal curvatures note four values in two steps)
        if data.fingerprint is None:
            data.fingerprint = positions_fingerprint(data.positions if data.stored_positions is None
                                                     else data.stored_positions)
        fingerprint = data.fingerprint
    known = values_records(mesh)
    known.update({name: fingerprint for name in names})
    mesh[VALUES_POSITIONS] = known


def values_records(mesh):
    """{value name: fingerprint} kept on ``mesh`` (a copy; :func:`note_values_computed`)."""
    stored = mesh.get(VALUES_POSITIONS)
    return stored.to_dict() if hasattr(stored, "to_dict") else {}


def restore_values_records(mesh, records):
    """Put back what :func:`values_records` returned."""
    mesh[VALUES_POSITIONS] = records


def stale_values(mesh, names, positions):
    """Of ``names``, those computed at other positions than ``positions: (n,3)`` (values without
    a record, from older versions or other tools, are not judged)."""
    known = mesh.get(VALUES_POSITIONS, {})
    if not any(name in known for name in names):
        return []
    now = positions_fingerprint(positions)
    return [name for name in names if name in known and known[name] != now]


def _edited_shape_key(obj):
    """The shape key Edit Mode shows and edits when it is not the basis, else None."""
    keys = obj.data.shape_keys
    key = obj.active_shape_key
    if keys is None or key is None or key == keys.reference_key:
        return None
    return key


def _read_shape_key(key, n):
    """(n,3) float64 positions of shape key ``key`` (synced from Edit Mode by the caller)."""
    return _foreach_get(key.data, "co", np.float32, 3 * n).reshape(n, 3).astype(np.float64)


def _keys_relative_to(keys, basis):
    """The shape keys whose positions are offsets from ``basis``, directly or through others
    (none when the keys are absolute, ``use_relative`` off: each is a whole shape of its own)."""
    dependent = []
    if not keys.use_relative:
        return dependent
    for key in keys.key_blocks:
        seen, parent = {key.name}, key.relative_key
        while parent is not None and parent != basis and parent.name not in seen:
            seen.add(parent.name)
            parent = parent.relative_key
        if key != basis and parent == basis:
            dependent.append(key)
    return dependent


def x_mirror_pairs(data):
    """``(sources, targets)``, (k,) int64 each, of Mesh Symmetry X (``Mesh.use_mirror_x``) in Edit
    Mode, as Blender's own Smooth Vertices applies it: each selected vertex and the unselected
    vertex at its mirror image ``(-x, y, z)`` (:func:`~..core.symmetry.mirror_partners`, at the
    positions read; hidden ones too, as in Blender, unless flagged selected). None outside Edit
    Mode or with X off when read. Found once, then kept: a live session keeps them through Tab
    and a change of the setting. Topology Mirror is not followed: partners are found by position."""
    if data.mirror_pairs is None:
        data.mirror_pairs = False
        if data.edit_mode and data.mirror_selection is not None:
            selected, flagged = data.mirror_selection
            sources = np.flatnonzero(selected)
            partners = mirror_partners(data.positions, sources, axis=0)
            keep = partners >= 0
            keep[keep] = ~flagged[partners[keep]]
            data.mirror_pairs = (sources[keep], partners[keep])
    return data.mirror_pairs or None


def mirrored(data, positions):
    """``positions: (n,3)`` with :func:`x_mirror_pairs`' targets at the mirror images of their
    sources' positions (a copy), or ``positions`` itself when nothing follows."""
    pairs = x_mirror_pairs(data)
    if pairs is None or not len(pairs[0]):
        return positions
    sources, targets = pairs
    out = np.array(positions, dtype=np.float64, copy=True)
    out[targets] = out[sources]
    out[targets, 0] *= -1.0
    return out


def write_positions(data, positions, changed=None):
    """Write ``positions: (n,3)`` back to the mesh, once.

    ``changed: (n,) bool`` limits Edit-Mode writes to vertices that moved.
    """
    mesh = data.mesh
    if data.edit_mode:
        bm = bmesh.from_edit_mesh(mesh)
        index = None if changed is None else np.flatnonzero(changed)
        if index is None or len(index) == len(positions):
            for v, co in zip(bm.verts, positions.tolist()):  # no index lookups: 10% faster
                v.co = co
        else:
            bm.verts.ensure_lookup_table()
            verts = bm.verts
            for i, co in zip(index.tolist(), positions[index].tolist()):
                verts[i].co = co
        # update_edit_mesh does not recompute normals: without this the Edit-Mode shading and the
        # normal-based tools (Shrink/Fatten, Extrude along normals) use the old shape's.
        bm.normal_update()
        bmesh.update_edit_mesh(mesh, loop_triangles=True, destructive=False)
        return
    flat = np.ascontiguousarray(positions, dtype=np.float32).reshape(-1)
    if data.shape_key is not None:
        # Positions read from the shape key Edit Mode showed, written in Object Mode (Tab during a
        # live enhancement): they belong to that key, not to the basis.
        data.shape_key.data.foreach_set("co", flat)
        mesh.update()
        return
    attr = mesh.attributes.get("position")
    if attr is not None and attr.data_type == "FLOAT_VECTOR" and len(attr.data) == len(positions):
        attr.data.foreach_set("vector", flat)
        if len(positions):
            # Blender 4.2 keeps the loop triangles (how quads and n-gons are split, for drawing and
            # for Lapis' next call) of the old positions after a write through the attribute, even
            # past mesh.update(); a vertex's own setter tags the positions as changed (5.3 needs
            # none of this). The same value written again: nothing moves.
            vertex = mesh.vertices[0]
            vertex.co = vertex.co
    else:
        mesh.vertices.foreach_set("co", flat)
    keys = mesh.shape_keys
    if keys is not None:
        # The basis shape key is what the viewport shows; keep it in step with the positions, and
        # move the keys relative to it by as much, so they keep their offsets (as Blender does
        # when the basis is edited in Edit Mode).
        basis = keys.reference_key
        if data.shape_origins is None:
            n = 3 * len(positions)
            data.shape_origins = (_foreach_get(basis.data, "co", np.float32, n),
                                  {key.name: _foreach_get(key.data, "co", np.float32, n)
                                   for key in _keys_relative_to(keys, basis)})
        basis_origin, key_origins = data.shape_origins
        moved = flat - basis_origin
        basis.data.foreach_set("co", flat)
        for name, origin in key_origins.items():
            key = keys.key_blocks.get(name)
            if key is not None:  # (unless renamed since, during a live enhancement)
                key.data.foreach_set("co", origin + moved)
    mesh.update()


def _replace_attribute(mesh, name, data_type):
    attr = mesh.attributes.get(name)
    if attr is not None and (attr.data_type != data_type or attr.domain != "POINT"):
        mesh.attributes.remove(attr)
        attr = None
    if attr is None:
        mesh.attributes.new(name, data_type, "POINT")
    # Look the attribute up again: in Blender 4.2 a reference goes stale when another is added.
    return mesh.attributes[name]


def _bmesh_layer(layers, name):
    layer = layers.get(name)
    return layer if layer is not None else layers.new(name)


def _write_point_attribute(data, name, data_type, values):
    """Store per-vertex ``values`` as a POINT attribute of ``data_type`` ('FLOAT' or 'FLOAT_COLOR').

    Object Mode: one ``foreach_set``. Edit Mode: through a BMesh layer, so the values are
    part of the edit mesh (and its undo step) and survive leaving Edit Mode.
    """
    values = np.ascontiguousarray(values, dtype=np.float32)
    mesh = data.mesh
    if not data.edit_mode:
        key = "color" if data_type == "FLOAT_COLOR" else "value"
        _replace_attribute(mesh, name, data_type).data.foreach_set(key, values.reshape(-1))
        return
    bm = bmesh.from_edit_mesh(mesh)
    _remove_mismatched_edit_attribute(mesh, name, data_type)
    layers = bm.verts.layers.float_color if data_type == "FLOAT_COLOR" else bm.verts.layers.float
    layer = _bmesh_layer(layers, name)
    for v, value in zip(bm.verts, values.tolist()):
        v[layer] = value
    bmesh.update_edit_mesh(mesh, loop_triangles=False, destructive=False)


def remove_point_attribute(data, name):
    """Remove the POINT attribute ``name`` (FLOAT or FLOAT_COLOR) if the mesh has it."""
    if data.edit_mode:
        bm = bmesh.from_edit_mesh(data.mesh)
        for layers in (bm.verts.layers.float, bm.verts.layers.float_color):
            layer = layers.get(name)
            if layer is not None:
                layers.remove(layer)
        bmesh.update_edit_mesh(data.mesh, loop_triangles=False, destructive=False)
        return
    attr = data.mesh.attributes.get(name)
    if attr is not None and attr.domain == "POINT":
        data.mesh.attributes.remove(attr)


def write_point_values(data, name, values):
    """Store ``values: (n,)`` as a FLOAT attribute on the POINT domain (float32)."""
    _write_point_attribute(data, name, "FLOAT", values)


def read_point_attributes(data, requests):
    """Values of POINT attributes ``requests = [(name, data_type), ...]``: for each, (n,) float32
    for FLOAT, (n,4) for FLOAT_COLOR, or None if the mesh has no such attribute.

    In Edit Mode the attributes live in the edit mesh (the mesh's own arrays are stale there):
    it is synced once and read through a copy (:func:`_synced_copy`; at 1M vertices a color
    attribute takes 0.86 s element by element, 0.23 s with the sync).
    """
    if not data.edit_mode:
        return [_read_point_attribute(data.mesh, name, data_type) for name, data_type in requests]
    bm = bmesh.from_edit_mesh(data.mesh)
    layers = [(bm.verts.layers.float_color if data_type == "FLOAT_COLOR" else bm.verts.layers.float).get(name)
              for name, data_type in requests]
    if all(layer is None for layer in layers):
        return [None] * len(requests)
    data.object.update_from_editmode()
    with _synced_copy(data.mesh) as synced:
        if synced is not None:
            return [_read_point_attribute(synced, name, data_type) if layer is not None else None
                    for (name, data_type), layer in zip(requests, layers)]
    return [_read_edit_layer(bm, layer, data_type) for (_, data_type), layer in zip(requests, layers)]


def _read_edit_layer(bm, layer, data_type):
    """A BMesh vertex layer's values, element by element (None for no layer)."""
    if layer is None:
        return None
    if data_type == "FLOAT_COLOR":
        return np.array([tuple(v[layer]) for v in bm.verts], dtype=np.float32).reshape(-1, 4)
    return np.fromiter((v[layer] for v in bm.verts), dtype=np.float32, count=len(bm.verts))


def _read_point_attribute(mesh, name, data_type):
    attr = mesh.attributes.get(name)
    if attr is None or attr.domain != "POINT" or attr.data_type != data_type:
        return None
    width = 4 if data_type == "FLOAT_COLOR" else 1
    out = np.empty(len(attr.data) * width, dtype=np.float32)
    attr.data.foreach_get("color" if width == 4 else "value", out)
    return out.reshape(-1, 4) if width == 4 else out


def _remove_mismatched_edit_attribute(mesh, name, data_type):
    attr = mesh.attributes.get(name)
    if attr is not None and (attr.data_type != data_type or attr.domain != "POINT"):
        mesh.attributes.remove(attr)


#: Per-vertex values Lapis writes (FLOAT, POINT); each shown through ``name + "_color"``.
VALUE_ATTRIBUTES = ("mean_curvature_uniform", "mean_curvature", "gaussian_curvature", "principal_curvature_max",
                    "principal_curvature_min", "shape_index", "curvedness")
LAPIS_COLORS = frozenset(name + "_color" for name in VALUE_ATTRIBUTES)


def write_point_colors(data, name, rgba):
    """Store ``rgba: (n,4)`` (scene-linear) as a FLOAT_COLOR POINT color attribute.

    Makes it the active color attribute, so Solid shading in Attribute mode shows it at once
    (exporters that write the active color, PLY and OBJ, then write it too). It becomes the
    render color (what renders use) only in place of none or of another Lapis color: a scan's
    own colors stay the rendered ones.
    """
    _write_point_attribute(data, name, "FLOAT_COLOR", rgba)
    mesh = data.mesh
    colors = mesh.color_attributes
    attr = colors.get(name)
    if attr is not None:
        render = colors.render_color_index
        rendered = colors[render].name if 0 <= render < len(colors) else None
        colors.active_color = attr
        if rendered is None or rendered in LAPIS_COLORS or rendered == name:
            colors.render_color_index = colors.active_color_index
    mesh.update()


def read_vertex_group(obj, name, invert=False):
    """(n,) float64 weights of vertex group ``name`` (0 where a vertex is not in it); ``1 - w`` if ``invert``.

    Raises ``KeyError`` when the object has no such group. Blender exposes
    deform weights per vertex only, so this is a Python loop (~1 s per
    million vertices); it runs only when a group is chosen.
    """
    group = obj.vertex_groups[name]
    index = group.index
    mesh = obj.data
    if obj.mode == "EDIT":
        bm = bmesh.from_edit_mesh(mesh)
        layer = bm.verts.layers.deform.active
        if layer is None:
            weights = np.zeros(len(bm.verts))
        else:
            weights = np.fromiter((v[layer].get(index, 0.0) for v in bm.verts), dtype=np.float64,
                                  count=len(bm.verts))
    else:
        weights = np.zeros(len(mesh.vertices))
        for v in mesh.vertices:
            for g in v.groups:
                if g.group == index:
                    weights[v.index] = g.weight
                    break
    return 1.0 - weights if invert else weights

"""What the operators share: choosing meshes, refusing bad input, progress, messages."""

import functools
import time

import bpy
import numpy as np

from ..blender.mesh_io import LAPIS_COLORS, forget_deleted_meshes, read_mesh, read_positions, trim_kept_topologies
from ..core import fans, laplace, manifold
from ..core.curvature import FLOAT32_ROUNDING, part_volumes, wound_inward, zero_area_triangles
from ..core.memory import return_freed_memory, reuse_freed_memory
from ..core.parallel import run_concurrently

__all__ = ["LapisOperatorMixin", "PREPARATIONS", "Progress", "SMOOTHING_PREPARATIONS", "reusing_memory",
           "target_objects", "directions", "load_targets", "locked_reason", "outward", "poll_targets",
           "report_wound_inward", "typed", "wound_inward_throughout"]


def target_objects(context):
    """Mesh objects to act on, one per mesh data-block.

    Edit Mode: the meshes in Edit Mode. Object Mode: every selected mesh object, as Blender's
    own Object-Mode tools do (the active object only when it is selected too: after Select None
    nothing is changed). Selected objects count whether shown or not (a script's selection, a
    context override, a batch run over a file's hidden collections). A mesh that several of
    them share is taken through the active object if it is one of them (its modifiers, for
    With Modifiers), else through the first.
    """
    if context.mode == "EDIT_MESH":
        objects = list(getattr(context, "objects_in_mode_unique_data", None) or [context.edit_object])
    else:
        objects = list(getattr(context, "selected_objects", None) or [])
    active = getattr(context, "active_object", None)
    if active is not None and active in objects:
        objects.remove(active)
        objects.insert(0, active)
    seen, targets = set(), []
    for obj in objects:
        if obj is None or obj.type != "MESH" or obj.data in seen:
            continue
        seen.add(obj.data)
        targets.append(obj)
    return targets


def no_targets_reason(context):
    """Why :func:`target_objects` is empty, for a disabled button's tooltip and the panel."""
    active = getattr(context, "active_object", None)
    if context.mode != "EDIT_MESH" and active is not None and active.type == "MESH" and not active.select_get():
        return f"Select a mesh object ('{active.name}' is active but not selected)"
    return "Select a mesh object"


def locked_reason(obj):
    """Why Lapis cannot change ``obj``'s mesh (linked from a library, or a library override), or None."""
    if not getattr(obj.data, "is_editable", True):  # linked from a library: changes would be lost
        library = getattr(obj.data.library, "filepath", "") or "a library"
        return (f"'{obj.name}' uses mesh '{obj.data.name}' linked from {library}, which Lapis cannot change: "
                "make it local first (" + _make_local() + ")")
    if getattr(obj.data, "override_library", None) is not None:
        # Editable, but Blender keeps no geometry edits on an overridden mesh: positions written
        # are ignored, attributes dropped on save (Blender's own Edit Mode refuses it too).
        return (f"'{obj.name}' uses mesh '{obj.data.name}', a library override, whose geometry Blender does "
                "not let Lapis change: make it local first (" + _make_local(both=False) + ")")
    return None


def _make_local(both=True):
    """How to make a selected object's mesh local (``both``: and say what leaves it linked)."""
    return directions("Object > Relations > Make Local > Selected Objects and Data"
                      + ("; Selected Objects alone leaves the mesh linked" if both else ""),
                      "bpy.ops.object.make_local(type='SELECT_OBDATA') with the object selected"
                      + ("; type='SELECT_OBJECT' leaves the mesh linked" if both else ""))


def poll_targets(cls, context):
    """Shared ``poll``: explains in the tooltip why a button is disabled."""
    if context.mode not in {"OBJECT", "EDIT_MESH"}:
        cls.poll_message_set("Switch to Object Mode or mesh Edit Mode")
        return False
    targets = target_objects(context)
    if not targets:
        cls.poll_message_set(no_targets_reason(context))
        return False
    for obj in targets:  # (each refuses the whole call: say so before the click)
        locked = locked_reason(obj)
        if locked:
            cls.poll_message_set(locked)
            return False
    from .enhance_live import live_running  # (it imports this module)

    if live_running():  # what they changed, Cancel would throw away
        cls.poll_message_set("A live enhancement is running: apply or cancel it first")
        return False
    return True


def _problem(data):
    """Why Lapis refuses this mesh, or None."""
    name = data.object.name
    if data.n_vertices == 0:
        return f"'{name}' has no vertices"
    if data.topology.n_triangles == 0:
        return f"'{name}' has no faces: Lapis needs a surface (loose vertices and edges are not enough)"
    finite = np.isfinite(data.positions)
    bad = 0 if finite.all() else int((~finite.all(axis=1)).sum())  # (the count is slow: only when needed)
    if bad:
        return (f"'{name}' has {bad:,} {'vertex' if bad == 1 else 'vertices'} with NaN or infinite coordinates: "
                "delete or fix them first (mesh left unchanged)")
    return None


def _loose_edge_count(mesh):
    """Edges of ``mesh`` that no face corner uses (what Select All by Trait > Loose Geometry selects)."""
    corner_edges = np.empty(len(mesh.loops), dtype=np.int32)
    stored = mesh.attributes.get(".corner_edge") if not mesh.is_editmode else None
    if stored is not None and stored.domain == "CORNER" and len(stored.data) == len(corner_edges):
        stored.data.foreach_get("value", corner_edges)  # (9 ms at 1M; the loops' edge_index 0.8 s)
    else:
        mesh.loops.foreach_get("edge_index", corner_edges)
    used = np.zeros(len(mesh.edges), dtype=bool)
    used[corner_edges[(corner_edges >= 0) & (corner_edges < len(used))]] = True
    return int(len(used) - used.sum())


def defect_notes(data, orientation_matters=False, coincident=False, moves=False):
    """Warnings about defects Lapis works around: non-manifold edges, bow-ties, orientation, coincident
    vertices (and, once the curvature is known, :func:`report_zero_area`, :func:`report_wound_inward`).
    ``moves``: the call moves vertices (smoothing, enhancement), so a defect is said to keep vertices
    in place; else it computes curvature, and a defect is said to leave vertices without a value."""
    topology = data.topology
    notes = []
    # Counts of the connectivity alone: kept with it (a recount at each call: 3-4 ms at 1M).
    nonmanifold = topology.cached("lapis_nonmanifold_edge_count", lambda: int((topology.edge_face_count >= 3).sum()))
    bowties = topology.cached("lapis_bowtie_count", lambda: int(manifold.bowtie_vertices(topology).sum()))
    if nonmanifold or bowties:
        parts = [plural(nonmanifold, "non-manifold edge") if nonmanifold else "",
                 f"{bowties:,} bow-tie vert{'ices' if bowties != 1 else 'ex'}" if bowties else ""]
        effect = "are not moved" if moves else "get no curvature and show gray"
        see = directions("to see them: in Edit Mode, Select > Select All by Trait > Non Manifold, and on an open "
                         "mesh untick Boundaries in its panel",
                         "to select them: in Edit Mode, bpy.ops.mesh.select_non_manifold(extend=False, "
                         "use_boundary=False)")
        notes.append(" and ".join(p for p in parts if p) + f": the vertices there {effect} ({see})")
    if not data.evaluated:  # (the base mesh's edges against its own faces')
        loose = len(data.mesh.edges) - len(topology.edges)
        if loose > 0:  # (rare: count the edges no corner uses; a face using a vertex twice has an a-a edge)
            loose = _loose_edge_count(data.mesh)
        if loose > 0:
            notes.append(f"{plural(loose, 'loose edge')} (in no face): Lapis uses the faces' "
                         "edges only, so a loose edge makes no neighbors ("
                         # (In vertex select mode it selects vertices without edges only.)
                         + directions("in Edit Mode's edge select mode, Select > Select All by Trait > Loose "
                                      "Geometry shows them",
                                      "in Edit Mode, bpy.ops.mesh.select_mode(type='EDGE'), then "
                                      "bpy.ops.mesh.select_loose() selects them") + ")")
    if orientation_matters:
        flipped = manifold.inconsistent_edge_count(topology)
        if flipped:
            notes.append(f"{plural(flipped, 'edge')} between faces of opposite orientation: "
                         f"the sign of the curvature is unreliable there (to fix: {recalculate_outside()})")
    if coincident:
        count = int(manifold.coincident_triangles(data.positions, topology).sum())
        if count:
            notes.append(f"{plural(count, 'triangle')} with coincident vertices: their vertices "
                         "get no curvature (to fix: "
                         + on_the_whole_mesh("Mesh > Clean Up > Merge by Distance", "bpy.ops.mesh.remove_doubles()")
                         + ")")
    return notes


def warn(operator, message):
    """A WARNING report, counted for :func:`report_summary`. (An override of
    ``report`` would not be called: Blender's own function shadows it on the instance.)"""
    operator.lapis_warnings = getattr(operator, "lapis_warnings", 0) + 1
    operator.report({"WARNING"}, message)


def with_interface():
    """Whether Blender runs with its interface: a status bar shows the reports, and advice can
    name keys and menus (not so in ``blender --background`` nor in the bpy module, which has a
    window all the same: the batch script's log)."""
    return not bpy.app.background


def directions(ui, script):
    """Advice worded for whoever reads it: ``ui`` (menus, keys, ticks, the panels' labels) with
    Blender's interface (:func:`with_interface`), else ``script``, what a script or the batch
    script does instead (the bpy call, the operator property's identifier)."""
    return ui if with_interface() else script


def on_the_whole_mesh(ui, script):
    """A fix applied to every vertex, in :func:`directions`' wording: in Edit Mode, select all,
    then the ``ui`` menu steps or the ``script`` bpy calls."""
    return directions(f"in Edit Mode, select all, then {ui}",
                      f"in Edit Mode, bpy.ops.mesh.select_all(action='SELECT'), then {script}")


def recalculate_outside():
    """How to make every face point outward, in :func:`directions`' wording."""
    return on_the_whole_mesh("Mesh > Normals > Recalculate Outside",
                             "bpy.ops.mesh.normals_make_consistent(inside=False)")


def report_summary(operator, level, message):
    """A call's closing report. Blender's status bar shows only the last report, so a summary
    after warnings (:func:`warn`: a defect found, modifiers left out) hid them behind an Info
    line: with a window it is then a WARNING itself and says how many came before it. (Headless,
    every report is printed: the batch script keeps its summaries as progress, not warnings.)"""
    earlier = getattr(operator, "lapis_warnings", 0)
    operator.lapis_warnings = 0
    if earlier and with_interface():
        level = {"WARNING"}
        message += f" ({plural(earlier, 'warning')} before this: see the Info editor)"
    operator.report(level, message)


def plural(count, word):
    """"1 iteration", "10 iterations"."""
    return f"{count:,} {word}{'' if count == 1 else 's'}"


def duration(seconds):
    """How long a call took, for its summary: "under 1 ms", "3 ms", "0.74 s", "12.5 s", "140 s"
    (two decimals of a second printed a fast call as "0.00 s")."""
    ms = round(seconds * 1000)
    if ms < 1:
        return "under 1 ms"
    if ms < 100:
        return f"{ms} ms"
    if seconds < 9.995:
        return f"{seconds:.2f} s"
    return f"{seconds:.1f} s" if seconds < 99.95 else f"{seconds:.0f} s"


def report_zero_area(operator, data, defined, area):
    """Warn about triangles of zero area whose corners are not coincident (collinear, to the float32
    rounding of Blender's positions: a T-junction, a vertex on an edge), which leave their vertices
    without a mean curvature
    (``defined``: what it left defined). Triangles with coincident corners were reported when
    the mesh was read. Costs nothing when every vertex has a value."""
    if defined.all():
        return
    zero = zero_area_triangles(data.positions, data.topology, area, rounding=FLOAT32_ROUNDING)
    if not len(zero):
        return
    count = int(np.count_nonzero(~manifold.coincident_triangles(data.positions, data.topology)[zero]))
    if count:
        warn(operator, f"'{data.object.name}' has {plural(count, 'triangle')} of zero "
                       "area (collinear corners, to the rounding of the positions): their vertices get "
                       "no mean curvature (to fix: "
                       + on_the_whole_mesh("Mesh > Clean Up > Degenerate Dissolve, then Face > Triangulate Faces",
                                           "bpy.ops.mesh.dissolve_degenerate(), then "
                                           "bpy.ops.mesh.quads_convert_to_tris()")
                       + ")")


def _winding(data, area, positions=None):
    """``'inward'`` when ``data``'s surface is closed, consistently wound and every closed part of
    it encloses a negative volume (at ``positions``, default its own): every normal points in.
    ``'mixed'`` when the whole encloses a negative volume but some parts a positive one (inside
    out, or cavities: which, only a part's place could tell). Else None. A few passes over the
    vertices after signed mean curvature at the same positions (its normal sums are reused)."""
    V = data.positions if positions is None else positions
    if manifold.inconsistent_edge_count(data.topology) or not wound_inward(V, data.topology, area):
        return None
    volumes = part_volumes(V, data.topology, area)
    return "inward" if np.all(volumes[volumes != 0.0] < 0.0) else "mixed"


def wound_inward_throughout(data, area, positions=None):
    """True when every closed part of ``data``'s surface is wound inward (:func:`_winding`)."""
    return _winding(data, area, positions) == "inward"


def report_wound_inward(operator, data, area):
    """Warn when :func:`wound_inward_throughout`, and say so: the caller then negates the signed
    values, so that they are positive where the surface is convex towards its outside (SPEC 1.2:
    a sphere has H = +1/r), whichever way its faces are wound. Parts wound both ways are named
    and left as wound. Meshes with faces of opposite orientation were warned about when read."""
    winding = _winding(data, area)
    if winding == "inward":
        warn(operator, f"'{data.object.name}' has faces wound inward (its closed surface encloses a "
                       "negative volume): signed curvature is taken towards its outside, against its "
                       f"normals (to fix them: {recalculate_outside()})")
    elif winding == "mixed":
        warn(operator, f"'{data.object.name}' encloses a negative volume, but its closed parts are "
                       "wound both ways: signed curvature follows each part's normals, and is negative "
                       f"where an inside-out part bulges out (to fix: {recalculate_outside()})")
    return winding == "inward"


def outward(values, defined):
    """Signed ``values`` of a surface wound inward, turned to its outside (undefined stay 0.0)."""
    return np.where(defined, -values, 0.0)


#: Connectivity tables an operator will need, by name (see ``load_targets(prepare=...)``).
PREPARATIONS = {
    "corner_plan": lambda data: laplace.corner_plan(data.topology),  # curvature, Laplace-Beltrami
    "uniform_plan": lambda data: laplace.uniform_plan(data.topology),  # uniform iterations, curvature
    "cotan_plan": lambda data: laplace.cotan_plan(data.topology),  # Laplace-Beltrami iterations
}

#: What the smoothers of each method iterate with.
SMOOTHING_PREPARATIONS = {"UNIFORM": ("uniform_plan",), "COTAN": ("cotan_plan",)}


def prepare_topologies(loaded, orientation_matters=False, coincident=False, prepare=()):
    """Build the connectivity tables of new meshes on all cores: the defect checks and the
    ``prepare`` tables (names of :data:`PREPARATIONS`). Cached meshes cost nothing."""
    # First, side by side: the half-edge sort (then the edge table, and the half-edges the fan
    # walk follows), and what needs no sort: the coincident-vertex check, the walk's start corners.
    # A mesh prepared before keeps its edge table: what else a call needs of it (tables another
    # operator built, or ones dropped to save memory) is made when asked for.
    new = [not data.topology.has_table("edges") for data in loaded]
    tasks = []
    for data, is_new in zip(loaded, new):
        topology = data.topology
        if is_new:
            tasks.append(lambda t=topology: fans.half_edges(t))
        if coincident:  # every call: the positions may have changed
            tasks.append(lambda d=data: manifold.coincident_triangles(d.positions, d.topology))
        if is_new:
            tasks.append(lambda t=topology: fans.vertex_corners(t))  # the walk's start
            tasks.append(lambda t=topology: t.edge_face_count)  # waits for the sort
    run_concurrently(tasks)
    for data in loaded:
        # A new mesh's two tables (the edges, the walk's half-edges) exist now: no need to keep
        # the sort they came from between calls (its keys: 48 MB at 1M vertices).
        data.topology.forget_table("half_edges_by_edge")
    # Then one after the other, each spreading its random gathers over the cores itself (from a
    # worker thread it could not): the fan walk, the checks that use it, the gather plans.
    for data in loaded:
        topology = data.topology
        topology.fixed_vertices  # noqa: B018 - boundary | non-manifold | bow-tie
        if orientation_matters:
            manifold.inconsistent_edge_count(topology)
        for name in prepare:
            PREPARATIONS[name](data)
        # Only tables built from them use them: the successors take 10 ms to make again, the sort
        # (made again here if a mesh whose fans were dropped needed them) 0.1 s; 48 MB each at 1M.
        topology.forget_table("next_corner")
        topology.forget_table("half_edges_by_edge")
    trim_kept_topologies()  # now that the new tables are built, with their sizes


def _name_taken(obj, names):
    """The first of the attribute ``names`` a vertex group of ``obj`` already uses, or None.

    Blender keeps vertex groups and attributes in one namespace: it would store the attribute
    under another name ("mean_curvature.001"), or not at all in Edit Mode.
    """
    groups = obj.vertex_groups
    return next((name for name in names if groups.get(name) is not None), None)


#: How the refusals name an attribute's domain (as Blender's mesh Attributes panel does).
DOMAIN_WORDS = {"POINT": "Vertex", "EDGE": "Edge", "FACE": "Face", "CORNER": "Face Corner"}


def _type_name(attr, data_type):
    """``data_type``'s name as Blender's Attributes panel shows it (its own enum: new types too)."""
    items = attr.bl_rna.properties["data_type"].enum_items
    return items[data_type].name if data_type in items.keys() else data_type.title()


def _attribute_in_the_way(obj, names):
    """A refusal naming the first of the attribute ``names`` that ``obj``'s mesh already has as
    another type or on another domain than Lapis writes (FLOAT_COLOR for ``*_color``, else
    FLOAT, on vertices), or None. Such an attribute is the user's own (an INT ``mean_curvature``
    on faces, a byte color): replacing it would delete its data."""
    attributes = obj.data.attributes
    for name in names:
        attr = attributes.get(name)
        wanted = "FLOAT_COLOR" if name in LAPIS_COLORS else "FLOAT"
        if attr is not None and (attr.data_type != wanted or attr.domain != "POINT"):
            where = DOMAIN_WORDS.get(attr.domain, attr.domain.title())
            return (f"'{obj.name}' already has its own attribute '{name}' ({_type_name(attr, attr.data_type)}, "
                    f"{where}) where Lapis writes {_type_name(attr, wanted)} values on vertices: rename or delete it "
                    + directions("in Object Data > Attributes",
                                 f"(obj.data.attributes.remove(obj.data.attributes['{name}']))")
                    + " (mesh left unchanged)")
    return None


def _shape_key_note(data, changes):
    """Which shape Lapis used (and, for the operators that move vertices, changed)."""
    if data.evaluated:  # (With Modifiers: the keys are mixed in, as the viewport shows them)
        return ("has shape keys: Lapis used the evaluated mesh, the shape keys mixed in at their values "
                f"({directions('With Modifiers', 'use_evaluated')})")
    if data.shape_key is not None:
        return (f"has shape keys: Lapis used {'and changed ' if changes else ''}shape key "
                f"'{data.shape_key.name}', the one Edit Mode shows")
    if not changes:
        return "has shape keys: Lapis used the basis shape"
    if not data.mesh.shape_keys.use_relative:
        return "has absolute shape keys: Lapis used and changed the basis shape (the first key) only"
    return "has shape keys: Lapis used and changed the basis shape, and moved the keys relative to it with it"


def _other_users_note(context, data, depsgraph):
    """With Modifiers on a mesh that other selected objects share, whose modifiers make another
    shape of it: which object's the values are of (they are stored once, on the shared mesh).
    Compares the evaluated positions: modifiers of the same names with other settings count."""
    others = [o for o in getattr(context, "selected_objects", None) or []
              if o.data is data.mesh and o is not data.object]
    mine = data.positions.astype(np.float32)
    differ = []
    for other in others:
        evaluated = other.evaluated_get(depsgraph)
        shape = evaluated.to_mesh()
        try:
            if len(shape.vertices) != len(mine) or not np.array_equal(read_positions(shape).astype(np.float32), mine):
                differ.append(other.name)
        finally:
            evaluated.to_mesh_clear()
    if not differ:
        return []
    names = ", ".join(repr(name) for name in differ)
    return [f"shares its mesh with {names}, whose modifiers differ: the values are of '{data.object.name}' "
            "with its modifiers (stored once, on the shared mesh)"]


def load_targets(operator, context, need_selection=False, evaluated=False, orientation_matters=False,
                 coincident=False, prepare=(), writes=()):
    """Read every target mesh; on any refusal report it and return None (nothing was changed).

    ``evaluated=True`` reads the meshes with their modifiers applied. Defects Lapis works
    around are reported as warnings (``orientation_matters``: inconsistent face orientation,
    for signed curvature; ``coincident``: triangles with coincident vertices, for curvature).
    ``prepare``: names of :data:`PREPARATIONS` to build with the defect checks, on all cores.
    ``writes``: the point attributes the operator will write (refused where a vertex group has
    one of those names).
    """
    targets = target_objects(context)
    if not targets:
        operator.report({"ERROR"}, "No mesh object selected")
        return None
    depsgraph = context.evaluated_depsgraph_get() if evaluated else None
    forget_deleted_meshes()  # (their connectivity would otherwise stay until a file loads)
    loaded = []
    for obj in targets:
        if need_selection and obj.mode == "EDIT" and obj.data.total_vert_sel == 0 and len(targets) > 1:
            # Not part of the edit (as for Blender's Smooth Vertices): its defects, such as no
            # faces, must not stop the others. (Alone, it gets the no-selection message below.)
            continue
        locked = locked_reason(obj)
        if locked:
            operator.report({"ERROR"}, locked)
            return None
        taken = _name_taken(obj, writes)
        if taken:
            operator.report({"ERROR"}, f"'{obj.name}' has a vertex group named '{taken}', the attribute "
                                       "Lapis writes: rename the vertex group (mesh left unchanged)")
            return None
        in_the_way = _attribute_in_the_way(obj, writes)
        if in_the_way:
            operator.report({"ERROR"}, in_the_way)
            return None
        try:
            data = read_mesh(obj, depsgraph)
        except ValueError as error:
            operator.report({"ERROR"}, str(error))
            return None
        problem = _problem(data)
        if problem:
            operator.report({"ERROR"}, problem)
            return None
        loaded.append(data)
    nothing_selected = all(d.edit_mode for d in loaded) and not any(d.selected.any() for d in loaded)
    if need_selection and (not loaded or nothing_selected):
        operator.report({"ERROR"}, "No vertices selected: select the vertices to change in Edit Mode")
        return None
    prepare_topologies(loaded, orientation_matters, coincident, prepare)
    for data in loaded:
        notes = []
        if data.mesh.shape_keys is not None:
            notes.append(_shape_key_note(data, changes=need_selection))
        # (Curvature only, which offers With Modifiers: smoothing moves the base mesh, the cage,
        # as Blender's own vertex tools do, and a warning there could only be ignored.)
        if not need_selection and not evaluated and any(m.show_viewport for m in data.object.modifiers):
            notes.append("has modifiers: Lapis used the mesh without them "
                         f"({directions('With Modifiers', 'use_evaluated=True')} uses them)")
        if evaluated:
            notes += _other_users_note(context, data, depsgraph)
        if evaluated and data.edit_mode:  # Blender evaluates Edit Mode without these
            hidden = [m.name for m in data.object.modifiers if m.show_viewport and not m.show_in_editmode]
            if hidden:
                notes.append(f"has modifier{'s' if len(hidden) != 1 else ''} "
                             f"{', '.join(repr(name) for name in hidden)} off in Edit Mode: With Modifiers used "
                             "the mesh as Edit Mode shows it, without them (Object Mode, or "
                             + directions("their Edit Mode display", "their show_in_editmode")
                             + ", includes them)")
        # (The operators that move vertices are those that need a selection in Edit Mode.)
        notes += ["has " + note for note in defect_notes(data, orientation_matters, coincident, moves=need_selection)]
        if notes:
            warn(operator, f"'{data.object.name}' " + "; ".join(notes))
    return loaded


class Progress:
    """Window progress in the UI; in the background, a line at most every ``PRINT_EVERY`` seconds
    once the work has run that long (short calls stay quiet; batch scripts print their own steps)."""

    PRINT_EVERY = 2.0

    def __init__(self, context, total, label="Lapis"):
        self.wm = None if bpy.app.background else context.window_manager
        self.total = max(int(total), 1)
        self.label = label
        self.done = 0
        self.start = self.last_print = time.perf_counter()
        if self.wm is not None:
            self.wm.progress_begin(0, self.total)

    def _show(self, done):
        self.done = min(done, self.total)
        if self.wm is not None:
            self.wm.progress_update(self.done)
            return
        now = time.perf_counter()
        if now - self.last_print >= self.PRINT_EVERY:
            self.last_print = now
            print(f"{self.label}: {self.done:,} of {self.total:,} done, {now - self.start:.1f} s", flush=True)

    def advance(self, amount=1):
        self._show(self.done + amount)

    def callback(self, offset=0):
        """A ``progress(i, n)`` function for the core's iterations, shifted by ``offset``."""

        def update(i, n):
            self._show(offset + i)

        return update

    def end(self):
        if self.wm is not None:
            self.wm.progress_end()


def describe(targets, selection=False):
    """"34,835 vertices of 'Bunny'" or "70,000 vertices of 2 objects"; with ``selection``, what could
    move when that is fewer: "909 selected of 34,835 vertices of 'Bunny'" in Edit Mode, "909 of ..."
    where a vertex group pins the rest (``selected`` then excludes weight 0, :func:`.smooth.vertex_weights`)."""
    total = sum(d.n_vertices for d in targets)
    what = f"'{targets[0].object.name}'" if len(targets) == 1 else f"{len(targets)} objects"
    if selection:
        chosen = sum(int(np.count_nonzero(d.selected)) for d in targets)
        if chosen < total:  # Edit Mode, or a vertex group that pins some (weight 0)
            word = " selected" if any(d.edit_mode for d in targets) else ""
            return f"{chosen:,}{word} of {total:,} vertices of {what}"
    return f"{total:,} vertices of {what}"


def typed(value):
    """The float the user typed: Blender keeps float properties as float32 (0.4 → 0.4000000059604645);
    the shortest decimal of that float32 gives back 0.4, so operators and scripts compute the same."""
    return float(str(np.float32(value)))


#: Seconds without a Lapis call after which Blender's UI gives the memory kept for the next call
#: back to the system (:func:`..core.memory.return_freed_memory`). Scripts and ``--background``
#: jobs, where timers do not run, keep it until a file loads or Lapis is disabled.
RETURN_MEMORY_WHEN_IDLE = 30.0

_last_call = 0.0


def _return_memory_if_idle():
    """Timer: return the kept memory once Lapis has been idle long enough (else check again then)."""
    idle = time.monotonic() - _last_call
    if idle < RETURN_MEMORY_WHEN_IDLE:
        return RETURN_MEMORY_WHEN_IDLE - idle
    forget_deleted_meshes()  # objects deleted since: their connectivity goes too
    return_freed_memory()
    return None


def _timers_run():
    """Blender's UI runs timers; ``--background`` and the ``bpy`` module do not (and bpy 4.2
    crashes on exit with one still registered)."""
    return not bpy.app.background


def _kept_memory_returned_when_idle():
    global _last_call
    _last_call = time.monotonic()
    if _timers_run() and not bpy.app.timers.is_registered(_return_memory_if_idle):
        bpy.app.timers.register(_return_memory_if_idle, first_interval=RETURN_MEMORY_WHEN_IDLE)


def stop_returning_memory():
    """Unregister the idle timer (Lapis disabled; the memory is returned right away instead)."""
    if bpy.app.timers.is_registered(_return_memory_if_idle):
        bpy.app.timers.unregister(_return_memory_if_idle)


def _call_ended():
    trim_kept_topologies()  # the call may have added tables after its preparation (valences ...)
    _kept_memory_returned_when_idle()


def reusing_memory(method):
    """Decorator for ``execute(self, context)`` / ``invoke(self, context, event)``: big temporaries
    reuse freed memory (:mod:`..core.memory`), kept for the next call until Lapis is idle
    (:data:`RETURN_MEMORY_WHEN_IDLE`). Blender checks the argument count, so it is kept."""
    if method.__code__.co_argcount == 3:

        @functools.wraps(method)
        def invoke(self, context, event):
            self.lapis_warnings = 0  # (see report_summary)
            try:
                with reuse_freed_memory():
                    return method(self, context, event)
            finally:
                _call_ended()

        return invoke

    @functools.wraps(method)
    def execute(self, context):
        self.lapis_warnings = 0  # (see report_summary)
        try:
            with reuse_freed_memory():
                return method(self, context)
        finally:
            _call_ended()

    return execute


class LapisOperatorMixin:
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return poll_targets(cls, context)

    @staticmethod
    def clock():
        return time.perf_counter()

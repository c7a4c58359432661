"""``mesh.lapis_smooth``: uniform or Laplace–Beltrami smoothing of the selected meshes."""

import bpy
import numpy as np
from bpy.props import EnumProperty

from ..blender.mesh_io import VALUE_ATTRIBUTES, mirrored, read_vertex_group, write_positions, x_mirror_pairs
from ..core.laplace import largest_magnitude
from ..core.quality import new_flips
from ..core.clamped import smooth_clamped
from ..core.implicit_smoothing import smooth_implicit
from ..core.taubin import smooth_taubin, taubin_gains, taubin_mu
from ..properties import (SMOOTH_METHOD_ITEMS, TAUBIN_LAPLACIAN_ITEMS, clamp_weights_property,
                          invert_vertex_group_property, item_description, iterations_property, pass_band_property,
                          preserve_volume_property, step_property, time_step_property, vertex_group_property)
from . import common
from .common import (SMOOTHING_PREPARATIONS, LapisOperatorMixin, Progress, describe, duration, load_targets,
                     plural, report_summary, reusing_memory, typed)
from .curvature import legend_mesh_names

METHOD_LABEL = {"UNIFORM": "uniform", "COTAN": "Laplace-Beltrami", "TAUBIN": "Taubin", "IMPLICIT": "implicit"}


def vertex_weights(operator, data):
    """Per-vertex step factor of one target: Edit-Mode selection times the chosen vertex group.

    Returns None when every vertex may move fully, and False (after an ERROR
    report) when the group does not exist.
    """
    weights = data.selected.astype(float) if data.edit_mode else None
    data.some_selected = not data.selected.all()  # (Edit Mode: a part selected, for fixed_advice)
    name = operator.vertex_group
    if name:
        if name not in data.object.vertex_groups:
            choose = common.directions("choose one of its vertex groups, or leave Vertex Group empty",
                                       "set vertex_group to one of its vertex groups, or to ''")
            operator.report({"ERROR"}, f"'{data.object.name}' has no vertex group '{name}': {choose} "
                                       "(mesh left unchanged)")
            return False
        group = read_vertex_group(data.object, name, operator.invert_vertex_group)
        weights = group if weights is None else weights * group
        may_move = data.selected & (group > 0)  # what may move, for the report
        # (Which vertices the group keeps in place, for fixed_advice: all of them, some, none.)
        pins = not np.array_equal(may_move, data.selected)
        data.pinned_by_group = (name, operator.invert_vertex_group, not may_move.any()) if pins else None
        data.selected = may_move
    return weights


def explicit_smoother(method, clamp_weights=False):
    """``smoother(V, topology, iterations, step, weights, progress) -> V'`` for UNIFORM / COTAN."""

    def smoother(V, topology, iterations, step, weights, progress):
        return smooth_clamped(V, topology, method, iterations, step, weights, progress, clamp_weights=clamp_weights)

    return smoother


def smooth_targets(operator, context, targets, method, iterations, step, clamp_weights=False, smoother=None):
    """Smoothed positions ``(n,3) float64`` of every target, nothing written yet (None if refused).

    Edit Mode smooths the selected vertices only; a vertex group scales each
    vertex's step by its weight (0 pins, 1 moves fully). ``clamp_weights``:
    Laplace-Beltrami with each cotan edge weight clamped to >= 0. ``smoother``
    replaces the explicit UNIFORM/COTAN iteration (Taubin, implicit).
    """
    smoother = smoother or explicit_smoother(method, clamp_weights)
    weights = [vertex_weights(operator, data) for data in targets]
    if any(w is False for w in weights):
        return None
    progress = Progress(context, iterations * len(targets), f"Lapis {method.lower()} smoothing (iterations)")
    try:
        results = []
        for k, (data, w) in enumerate(zip(targets, weights)):
            try:
                results.append(smoother(data.positions, data.topology, iterations, step, w,
                                        progress.callback(k * iterations)))
            except ValueError as error:  # the core refuses results it cannot represent
                operator.report({"ERROR"}, f"'{data.object.name}': {error} (mesh left unchanged)")
                return None
        return results
    finally:
        progress.end()


def draw_vertex_group(layout, owner, context, text="Vertex Group", only_if_groups=False):
    """The Vertex Group row: ``owner.vertex_group`` searched in the active mesh's groups, and the invert toggle.

    ``owner`` is an operator (redo panel) or the scene settings (sidebar). ``only_if_groups``
    hides it for a mesh without groups, unless a name is set (a group deleted since, or of
    another mesh): the buttons would refuse that name, so it must stay visible to be cleared.
    """
    obj = context.active_object
    if obj is None or obj.type != "MESH" or (only_if_groups and not obj.vertex_groups and not owner.vertex_group):
        return
    row = layout.row(align=True)
    row.prop_search(owner, "vertex_group", obj, "vertex_groups", text=text)
    row.prop(owner, "invert_vertex_group", text="", icon="ARROW_LEFTRIGHT")


def write_all(operator, targets, results, advice="use a smaller alpha", changed=None, count_flips=True):
    """Write every result once, or nothing if any would not fit Blender's float32 positions
    (``advice`` says what to change then). ``changed``: per target, the (n,) bool vertices to
    write, when the mesh no longer holds the positions read (a live session's last α); else
    those whose result differs from them. In Edit Mode with Mesh Symmetry X the selected
    vertices' mirror partners follow (:func:`~..blender.mesh_io.mirrored`).

    Returns the number of triangles flipped (turned by more than 90°), except folds the result
    undid (:func:`~..core.quality.new_flips`: groups of turned triangles folded over before and
    not after), or None when refused (0 without ``count_flips``: a caller that counted its own).
    """
    limit = float(np.finfo(np.float32).max) / 2
    for data, after in zip(targets, results):
        if not largest_magnitude(after) < limit:  # (NaN and inf fail it too: one pass, no temporaries)
            if not largest_magnitude(data.positions) < limit:  # (no setting helps: the mesh is there already)
                advice = f"its coordinates reach beyond {limit:.3g} already: move or scale it nearer the origin"
            operator.report({"ERROR"}, f"'{data.object.name}': the result would overflow Blender's "
                                       f"coordinates; {advice} (mesh left unchanged)")
            return None
    flipped = 0
    for k, (data, after) in enumerate(zip(targets, results)):
        before = data.positions
        after = mirrored(data, after)
        # As Blender keeps them, float32: a change below their rounding (smoothing a flat regular
        # grid: its Laplacian is zero up to rounding) moves nothing.
        stored = after.astype(np.float32)  # (what is written: converted once)
        differs = stored != before
        moved = differs[:, 0] | differs[:, 1] | differs[:, 2]  # (any(axis=1): slow)
        write_positions(data, stored, changed=moved if changed is None else changed[k])
        data.moved = bool(moved.any())
        # (only asked when nothing moved: then whether anything changed before the rounding)
        data.changed_below_rounding = not data.moved and not np.array_equal(after, before)
        pairs = x_mirror_pairs(data)
        data.mirror_followed = int(moved[np.unique(pairs[1])].sum()) if pairs is not None else 0
        data.folds_undone = 0
        if not count_flips:
            continue
        # Not folds the result undid (folded before, not after): smoothing a scan turns its folds
        # back into line, and an enhanced mesh's flipped patches. Folded before and after (a
        # triangle wound against its neighbors, a sharp ridge): counted, as a new fold there
        # cannot be told apart. (Both states finite: the positions as read were checked, the
        # result just now.)
        flips, data.folds_undone = new_flips(before, after, data.topology, with_undone=True)
        flipped += len(flips)
    return flipped


def stale_values_note(context, targets, current=()):
    """After :func:`write_all`: a reminder when meshes that moved carry curvature values computed
    before the move (other than ``current``, just computed again), else "". Marks the legend
    stale when one of the meshes it was computed on moved."""
    moved = [d for d in targets if d.moved]
    names = [name for name in VALUE_ATTRIBUTES if name not in current]
    if not any(name in d.mesh.attributes for d in moved for name in names):
        return ""
    settings = getattr(context.scene, "lapis", None)
    if settings is not None and settings.legend_attribute not in current:
        shown_on = legend_mesh_names(settings)
        if any(d.mesh.name in shown_on and settings.legend_attribute in d.mesh.attributes for d in moved):
            settings.legend_stale = True
    return "; curvature values and colors still describe the mesh before this change: compute them again"


def idle_setting(iterations, step=None, alpha=None, count="iteration"):
    """The setting that makes a call move nothing whatever the mesh, for :func:`unmoved_note`:
    0 iterations (``count``: "solver step" for implicit smoothing), a step of 0, α = 1
    (x_out + 1 (x_in - x_out) is the input); else None."""
    if iterations == 0:
        return f"0 {count}s"
    if step == 0.0:
        return common.directions("a Step of 0", "step=0")
    if alpha == 1.0:
        return common.directions("an Alpha of 1", "alpha=1") + ", which gives the mesh back as it was"
    return None


def unmoved_note(targets, fixed_note, idle=None):
    """After :func:`write_all`: "; nothing moved: <why>" when no vertex did for another reason
    than :func:`fixed_advice`'s, else "". ``idle``: :func:`idle_setting`'s, the settings' reason
    (0 iterations, a step of 0, α = 1); else the mesh's: every change was below the float32
    rounding of its coordinates, or there was none (the Laplacian is zero at every vertex that
    may move: the mesh is already smooth there, as a flat regular grid is)."""
    if fixed_note or any(d.moved for d in targets):
        return ""
    if idle:
        return f"; nothing moved: {idle}"
    if any(getattr(d, "changed_below_rounding", False) for d in targets):
        return ("; nothing moved: every change was below the float32 rounding of the coordinates (the mesh is "
                "already smooth where it may move)")
    return ("; nothing moved: the Laplacian is zero at every vertex that may move (the mesh is already smooth "
            "there, as a flat regular grid is)")


def mirror_note(targets):
    """After :func:`write_all`: how many unselected vertices moved with their selected partners
    under Mesh Symmetry X (Edit Mode), else ""."""
    count = sum(d.mirror_followed for d in targets)
    if not count:
        return ""
    note = f"; X Mirror: {count:,} unselected {'vertex' if count == 1 else 'vertices'} followed"
    if any(d.mirror_followed and d.mesh.use_mirror_topology for d in targets):
        note += " (found by position: Topology Mirror is not followed)"
    return note


def _pinned_reason(data):
    """Why none of ``data``'s vertices could move (:func:`fixed_advice`), one cause if it is one."""
    which = "selected vertex" if data.edit_mode and getattr(data, "some_selected", False) else "vertex"
    pinned = getattr(data, "pinned_by_group", None)
    if pinned is None:
        return f"every {which} is on a boundary, a non-manifold edge or a bow-tie, and those never move"
    name, inverted, every = pinned
    group = f"the inverted vertex group '{name}'" if inverted else f"vertex group '{name}'"
    if every:  # (the group alone pins them all)
        return (f"{group} gives every {which} weight 0 "
                + ("(its weights are all 1)" if inverted else "(it is empty, or its weights are 0)"))
    return (f"every {which} is on a boundary, a non-manifold edge or a bow-tie, or of weight 0 in {group}, "
            "and those never move")


def fixed_advice(targets):
    """A note when no vertex can move at all (every one fixed, unselected or of weight 0), else "":
    its one cause when every target has the same (:func:`_pinned_reason`)."""
    if any((~d.topology.fixed_vertices & d.selected).any() for d in targets):
        return ""
    reasons = {_pinned_reason(d) for d in targets}
    reason = reasons.pop() if len(reasons) == 1 else None
    if any(d.mirror_followed for d in targets):  # (only the X Mirror partners moved, to their images)
        if reason:
            return f"; no selected vertex moved: {reason}"
        return ("; no selected vertex moved: every one is on a boundary, a non-manifold edge or a bow-tie "
                "(or of weight 0 in the vertex group), and those never move")
    if reason:
        return f"; nothing moved: {reason}"
    return ("; nothing moved: every vertex is on a boundary, a non-manifold edge or a bow-tie "
            "(or not selected, or of weight 0 in the vertex group), and those never move")


def draw_method(layout, operator):
    layout.prop(operator, "method")
    if operator.method == "COTAN":
        layout.prop(operator, "clamp_weights")
    elif operator.method == "TAUBIN":
        layout.prop(operator, "taubin_laplacian")
        layout.prop(operator, "pass_band")
    elif operator.method == "IMPLICIT":
        layout.prop(operator, "time_step")
        layout.prop(operator, "preserve_volume")


#: What to make smaller when an enhancement flipped too many triangles to repair: with the
#: interface and headless (:func:`.common.directions`).
ENHANCE_CHANGE = ("a smaller Alpha or fewer Iterations, or Enhance and Repair",
                  "a smaller alpha or fewer iterations, or bpy.ops.mesh.lapis_enhance_repair")
#: Above this share of a call's triangles flipped, a few uniform iterations will not repair them.
MANY_FLIPS = 0.01


def flip_advice(flipped, targets, change, repair_hint=True):
    """The flipped-triangle warning, after :func:`write_all`. ``change``: what to make smaller on
    undo, ``(ui, script)`` (the operator's settings as the panel names them, and their property
    identifiers: :func:`.common.directions`). A few flips: uniform smoothing
    repairs them. More than :data:`MANY_FLIPS` of the triangles that could move (the selection's
    in Edit Mode): a few iterations would not, so undo and change the settings. ``repair_hint``
    False (uniform smoothing made them): undo, unless the call was the repair itself (it turned
    folds back into line: a few more iterations finish it)."""
    if not flipped:
        return ""
    undone = sum(getattr(d, "folds_undone", 0) for d in targets)
    again = common.directions(f": undo (Ctrl+Z) and use {change[0]}", f": use {change[1]}")
    if not repair_hint:
        hint = (f": 1-2 more iterations may repair them (this one turned {undone:,} folded back into line)" if undone
                else again)
    elif flipped > MANY_FLIPS * _movable_triangles(targets):
        hint = again
    else:
        hint = ": try 2-3 iterations of uniform smoothing"
    # (Blender's own tool finds them: a fold is an edge whose faces' normals are over 90° apart.)
    return (f"; {plural(flipped, 'triangle')} flipped" + hint
            + common.directions("; to see the folds: in Edit Mode, Select > Sharp Edges with Sharpness 90°",
                                "; to select the folds: in Edit Mode, "
                                "bpy.ops.mesh.edges_select_sharp(sharpness=math.radians(90))"))


def _movable_triangles(targets):
    """The triangles with a vertex the call could move: all of them in Object Mode, those of the
    selection in Edit Mode."""
    count = 0
    for data in targets:
        T = data.topology.corners_by_triangle_corner
        selected = getattr(data, "selected", None)
        if selected is None or selected.all():
            count += T.shape[1]
        else:
            count += int(np.count_nonzero(selected[T[0]] | selected[T[1]] | selected[T[2]]))
    return count


class MESH_OT_lapis_smooth(LapisOperatorMixin, bpy.types.Operator):
    """Smooth the mesh with a Laplacian: uniform, Laplace-Beltrami, Taubin or implicit (Edit Mode: selected vertices)"""

    bl_idname = "mesh.lapis_smooth"
    bl_label = "Lapis Smooth"

    method: EnumProperty(name="Method", items=SMOOTH_METHOD_ITEMS, default="UNIFORM",
                         description="The smoothing: uniform or Laplace-Beltrami iterations, Taubin (without "
                                     "shrinking) or implicit (Solver Steps of Time Step, passed as iterations)")
    clamp_weights: clamp_weights_property()
    iterations: iterations_property()
    step: step_property()
    vertex_group: vertex_group_property()
    invert_vertex_group: invert_vertex_group_property()
    taubin_laplacian: EnumProperty(name="Taubin Laplacian", items=TAUBIN_LAPLACIAN_ITEMS, default="UNIFORM",
                                   description="The Laplacian of Taubin's two steps")
    pass_band: pass_band_property()
    time_step: time_step_property()
    preserve_volume: preserve_volume_property()

    @classmethod
    def description(cls, context, properties):
        # One tooltip per button (Uniform, Laplace-Beltrami, Taubin, Implicit) instead of the class's.
        what = item_description(SMOOTH_METHOD_ITEMS, properties.method)
        return f"{what} (Edit Mode: the selected vertices)" if what else cls.__doc__

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        draw_method(layout, self)
        # (Implicit smoothing's iterations are its solver steps, as the sidebar calls them.)
        layout.prop(self, "iterations", text="Solver Steps" if self.method == "IMPLICIT" else "Iterations")
        if self.method != "IMPLICIT":
            layout.prop(self, "step")
        draw_vertex_group(layout, self, context)

    def smoother(self):
        """The core function for ``method``, as ``smoother(V, topology, iterations, step, weights, progress)``."""
        if self.method == "TAUBIN":
            laplacian, pass_band = self.taubin_laplacian, typed(self.pass_band)

            def taubin(V, topology, iterations, step, weights, progress):
                return smooth_taubin(V, topology, laplacian, iterations, step, pass_band, weights, progress)

            return taubin
        if self.method == "IMPLICIT":
            time_step, preserve_volume = typed(self.time_step), self.preserve_volume
            self.implicit_notes = []

            def implicit(V, topology, iterations, step, weights, progress):
                X, info = smooth_implicit(V, topology, iterations, time_step, weights, preserve_volume, progress)
                if not info.converged:
                    self.implicit_notes.append("the implicit solver stopped before converging: " + common.directions(
                        "use a smaller Time Step, and more Solver Steps for as much smoothing",
                        "use a smaller time_step, and more iterations (solver steps) for as much smoothing"))
                if preserve_volume and not info.volume_preserved and info.message:
                    self.implicit_notes.append(info.message)
                if info.shrunk_parts:
                    # (Below 1 % a part is all but gone: a percentage like 8.3e-26 says less than that.)
                    size = (f"to {100 * info.smallest_spread:.2g} % of {'its' if info.shrunk_parts == 1 else 'their'} "
                            "size or less" if info.smallest_spread >= 0.01 else "to almost nothing, below 1 % of "
                            f"{'its' if info.shrunk_parts == 1 else 'their'} size,")
                    self.implicit_notes.append(
                        f"{plural(info.shrunk_parts, 'part')} shrank {size} (big implicit steps draw small closed "
                        "parts together fast): " + common.directions(
                            "undo (Ctrl+Z) and use a smaller Time Step or fewer Solver Steps, or Preserve Volume",
                            "use a smaller time_step or fewer iterations, or preserve_volume=True"))
                return X

            return implicit
        return explicit_smoother(self.method, self.clamp_weights)

    def flip_change(self):
        """What to make smaller when this call flipped too many triangles, ``(ui, script)`` (as the
        panel names it, and as the operator's properties: :func:`flip_advice`)."""
        return {"UNIFORM": ("fewer Iterations or a smaller Step", "fewer iterations or a smaller step"),
                "IMPLICIT": ("a smaller Time Step or fewer Solver Steps", "a smaller time_step or fewer iterations"),
                }.get(self.method) or self.smaller_step()

    def smaller_step(self):
        """The step setting to make smaller, ``(ui, script)``: Taubin's two, else Step."""
        if self.method == "TAUBIN":
            return "a smaller Step or Pass Band", "a smaller step or pass_band"
        return "a smaller Step", "a smaller step"

    def idle_setting(self):
        """:func:`idle_setting` of this call (implicit smoothing has no Step: its solver steps count)."""
        if self.method == "IMPLICIT":
            return idle_setting(self.iterations, count="solver step")
        return idle_setting(self.iterations, typed(self.step))

    def taubin_growth_note(self):
        """A warning when Taubin's pass-band boost grew some frequencies noticeably over the run, else ""."""
        if self.method != "TAUBIN":
            return ""
        step, pass_band = typed(self.step), typed(self.pass_band)
        growth = taubin_gains(step, taubin_mu(step, pass_band))[0] ** self.iterations  # (ran: both valid)
        if growth < 1.1:
            return ""
        return (f"; pass band {pass_band:g} with step {step:g} boosts some frequencies up to {growth:.3g}x over "
                f"{plural(self.iterations, 'iteration')}: the mesh may have grown (use a pass band of 0.01-0.1)")

    @reusing_memory
    def execute(self, context):
        start = self.clock()
        laplacian = self.taubin_laplacian if self.method == "TAUBIN" else self.method
        targets = load_targets(self, context, need_selection=True,
                               prepare=SMOOTHING_PREPARATIONS.get(laplacian, ()))
        if targets is None:
            return {"CANCELLED"}
        results = smooth_targets(self, context, targets, self.method, self.iterations, typed(self.step),
                                 smoother=self.smoother())
        if results is None:
            return {"CANCELLED"}
        # (as the redo panel names them, or their properties)
        advice = "use " + common.directions(*self.smaller_step())
        if self.method == "IMPLICIT":
            # (No time step overflows: the core refuses one that spreads the mesh out. Near the
            # largest coordinates, the volume's rescaling can: a flat part grows back thicker.)
            advice = "move or scale the mesh nearer the origin" + (common.directions(
                ", or untick Preserve Volume", ", or call with preserve_volume=False") if self.preserve_volume else "")
        flipped = write_all(self, targets, results, advice=advice)
        if flipped is None:
            return {"CANCELLED"}
        stuck = fixed_advice(targets) + self.taubin_growth_note()
        notes = getattr(self, "implicit_notes", None)
        if notes:
            stuck += "; " + "; ".join(dict.fromkeys(notes))
        level = {"WARNING"} if flipped or stuck else {"INFO"}
        clamp = ", weights clamped" if self.clamp_weights and self.method == "COTAN" else ""
        count = "solver step" if self.method == "IMPLICIT" else "iteration"
        report_summary(self, level, f"Smoothed {describe(targets, selection=True)} in {duration(self.clock() - start)} "
                                    f"({METHOD_LABEL[self.method]}{clamp}, {plural(self.iterations, count)})"
                             + mirror_note(targets)
                             + flip_advice(flipped, targets, self.flip_change(), self.method != "UNIFORM") + stuck
                             + unmoved_note(targets, stuck, self.idle_setting()) + stale_values_note(context, targets))
        return {"FINISHED"}

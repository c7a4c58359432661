"""The Blender session of a process (:class:`Session`: read an input, run its steps, write its
meshes) and one input through it (:func:`run_input`, :func:`process_one`). Imports bpy only when
a session opens."""

import contextlib
import os
import time

from .blender_output import _blender_message, _blender_output
from .common import EXIT_USAGE, PRINCIPAL_ATTRIBUTES, VALUE_ATTRIBUTES, BatchError
from .inputs import nonfinite_vertices, obj_vertex_uses
from .outputs import (Outputs, _check_complete, _check_ply, _is_point_float, _mesh_counts, _save_csv, _save_npy,
                      _unique_safe_names, point_values)
from .report import _warn
from .signals import _signals_held
from .steps import resolve_steps


def _ancestors(obj):
    parent = obj.parent
    while parent is not None:
        yield parent
        parent = parent.parent


def _scale_is_animated(obj):
    """True when keyframes (its action, NLA strips) or drivers set ``obj``'s scale."""
    data = obj.animation_data
    if data is None:
        return False
    paths = {driver.data_path for driver in data.drivers}
    users = [data] + [strip for track in data.nla_tracks for strip in track.strips]
    for user in users:
        paths.update(curve.data_path for curve in _action_curves(user))
    return bool(paths & {"scale", "delta_scale"})


def _action_curves(user):
    """The F-curves that animate the owner of ``user`` (its animation data, or an NLA strip): of
    a slotted action (4.4+, the only kind in 5.x) only those of the slot ``user`` is given, as
    one action can animate other objects through their own slots."""
    action = user.action
    if action is None:
        return []
    if not hasattr(user, "action_slot"):  # up to Blender 4.3: one action, one owner
        return list(action.fcurves)
    slot = user.action_slot
    if slot is None:
        return []  # (an action without a slot animates nothing)
    curves = []
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot)
            if bag is not None:
                curves += list(bag.fcurves)
    return curves


#: Constraint types that can set or read a scale (the others — Track To, Damped Track, Copy
#: Location or Rotation, Limit Location … — only place or turn an object, or read a location).
SCALE_CONSTRAINTS = frozenset({"COPY_SCALE", "COPY_TRANSFORMS", "CHILD_OF", "TRANSFORM", "LIMIT_SCALE",
                               "MAINTAIN_VOLUME", "STRETCH_TO", "ACTION", "ARMATURE", "TRANSFORM_CACHE",
                               "OBJECT_SOLVER", "CAMERA_SOLVER", "FOLLOW_TRACK"})


def _scale_constraints(obj):
    """``obj``'s constraints that act and can touch a scale (not muted, influence above 0)."""
    return [c for c in obj.constraints if c.type in SCALE_CONSTRAINTS and not getattr(c, "mute", False)
            and getattr(c, "enabled", True) and getattr(c, "influence", 1.0) > 0.0]


def _constraint_targets(bpy):
    """``{object name: (follower name, constraint name)}`` for the objects other objects'
    scale constraints read (:func:`_scale_constraints`: target, and the targets of Armature
    constraints)."""
    followed = {}
    for other in bpy.data.objects:
        for constraint in _scale_constraints(other):
            targets = [getattr(constraint, "target", None)]
            targets += [t.target for t in getattr(constraint, "targets", ())]
            for target in filter(None, targets):
                if target is not other:
                    followed.setdefault(target.name, (other.name, constraint.name))
    return followed


def _scale_held(obj, followed):
    """Why ``obj``'s world scale must stay on the object, or None.

    Constraints act after the object's own transform: the world matrix's scale from a Copy Scale
    or a Child Of moved into the mesh would be applied again by the constraint, and which of the
    many constraint types change the scale depends on their settings, so any of those that can
    (:data:`SCALE_CONSTRAINTS`, not muted, influence above 0) counts. A parent's
    constraints do not matter (the child's matrix is set against its parent's final matrix)."""
    if _scale_is_animated(obj):
        return "its scale is animated"
    animated = next((o for o in _ancestors(obj) if _scale_is_animated(o)), None)
    if animated is not None:
        return f"the scale of its parent '{animated.name}' is animated"
    held = _scale_constraints(obj)
    if held:
        names = ", ".join(repr(c.name) for c in held)
        return f"it has constraints ({names}), which can set its scale"
    if obj.name in followed:
        follower, constraint = followed[obj.name]
        return f"constraint '{constraint}' of '{follower}' follows its transform"
    return None


class _Shown:
    """Visibility flags the script cleared so the operators see every mesh of a .blend (hidden
    objects and collections are neither visible nor selectable), to put back in its .blend
    outputs: they keep the file's visibility."""

    def __init__(self):
        self.changed = []  # (owner, flag, the file's value)

    def clear(self, owner, flag):
        old = owner.hide_get() if flag == "hide" else getattr(owner, flag)
        if old:
            self._set(owner, flag, False)
            self.changed.append((owner, flag, old))

    def collections(self, layer_collection):
        """Every collection of a view layer (eye and monitor icons, selectability); excluded ones
        stay excluded (their objects are not in the view layer)."""
        self.clear(layer_collection, "hide_viewport")
        self.clear(layer_collection.collection, "hide_viewport")
        self.clear(layer_collection.collection, "hide_select")
        for child in layer_collection.children:
            if not child.exclude:
                self.collections(child)

    @staticmethod
    def _set(owner, flag, value):
        if flag == "hide":
            owner.hide_set(value)
        else:
            setattr(owner, flag, value)

    @contextlib.contextmanager
    def as_in_the_file(self):
        for owner, flag, old in self.changed:
            self._set(owner, flag, old)
        try:
            yield
        finally:
            for owner, flag, _ in self.changed:
                self._set(owner, flag, False)


class Session:
    """Blender work for one process: load, run steps, write. Imports bpy only when created."""

    def __init__(self, plan, log):
        with _signals_held():  # (a KeyboardInterrupt in Blender's start is swallowed, or crashes it)
            import bpy  # fails early, with a clear message, when bpy is missing
            from _lapis import ensure_lapis

            ensure_lapis()  # under the bpy module it also unregisters at exit (bpy 4.2 segfault)
        resolve_steps(plan.steps, bpy)
        self.bpy = bpy
        self.ensure_lapis = ensure_lapis
        self.plan = plan
        self.log = log

    def close(self):
        """Unregister what this run registered, now rather than at exit: the bpy 4.2 module crashes
        (SIGSEGV) at exit while Python operator classes are still registered."""
        from _lapis import unregister_lapis

        unregister_lapis()

    # ---- reading
    def load(self, path):
        """Replace the scene by ``path``'s content; return its mesh objects (selected, first active)."""
        bpy = self.bpy
        ext = os.path.splitext(path)[1].lower()
        in_file = {}
        bad = None if ext == ".blend" else nonfinite_vertices(path, in_file)
        if bad:  # (the importer would make them 0: refused like NaN in a .blend, by the operators)
            raise BatchError(f"{path}: {bad:,} {'vertex' if bad == 1 else 'vertices'} with NaN or infinite "
                             "coordinates (Blender's importer would read them as 0): fix them first")
        try:
            with _blender_output(path):
                if ext == ".blend":
                    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(path), load_ui=False)
                else:
                    bpy.ops.wm.read_factory_settings(use_empty=True)
                    importer = {".obj": bpy.ops.wm.obj_import, ".ply": bpy.ops.wm.ply_import,
                                ".stl": bpy.ops.wm.stl_import}[ext]
                    importer(filepath=os.path.abspath(path))
        except RuntimeError as error:
            raise BatchError(f"{path}: cannot read: {_blender_message(error)}") from None
        self.ensure_lapis()  # a factory reset may drop add-ons registered earlier
        self.source_format = ext
        self.current_input = path
        self.with_modifiers = {}  # value attribute -> computed with use_evaluated (see outputs)
        if ext == ".obj":
            _exact_obj_rotation(bpy)
        context = bpy.context
        if context.object is not None and context.object.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        objects = [o for o in context.view_layer.objects if o.type == "MESH"]
        if not objects:
            elsewhere = sum(o.type == "MESH" for o in bpy.data.objects)
            raise BatchError(f"{path}: no mesh object"
                             + (f" in the active view layer ({elsewhere} elsewhere in the file)" if elsewhere else ""))
        if not any(len(o.data.vertices) for o in objects):
            raise BatchError(f"{path}: the mesh is empty (no vertices)")
        imported = used = sum(len(o.data.vertices) for o in objects)
        if ext == ".obj" and len(objects) > 1:  # (objects can share vertices: each imports its copy)
            uses = obj_vertex_uses(path)
            if uses is not None and uses[0] == imported:  # (else it did not read the file as Blender)
                used = uses[1]
        self.dropped_vertices = max(0, in_file.get("vertices", used) - used)
        if self.dropped_vertices:  # (a PLY keeps them: the rows of its outputs are its vertex numbers)
            n = self.dropped_vertices
            _warn(f"{path}: {n:,} {'vertex' if n == 1 else 'vertices'} used by no face or edge "
                  f"{'was' if n == 1 else 'were'} dropped by Blender's OBJ importer: output rows follow the "
                  "imported vertices, not the file's vertex numbers")
        empty = [o.name for o in objects if not len(o.data.vertices)]
        if empty:  # (the operators refuse an empty mesh, and with it the file's other meshes)
            _warn(f"{path}: skipped {len(empty)} empty mesh object{'s' if len(empty) != 1 else ''} "
                  f"(no vertices): {', '.join(repr(name) for name in empty)}")
            objects = [o for o in objects if len(o.data.vertices)]
        for obj in context.view_layer.objects:
            obj.select_set(False)
        self.shown = _Shown()
        self.shown.collections(context.view_layer.layer_collection)
        for obj in objects:
            for flag in ("hide_viewport", "hide_select", "hide"):
                self.shown.clear(obj, flag)
            obj.select_set(True)
        context.view_layer.objects.active = objects[0]
        if ext == ".blend":
            self.apply_scale(objects, path)
        return objects

    def apply_scale(self, objects, path=""):
        """Give each mesh the scale (and shear) of its object's world transform, keeping where it is.

        The outputs hold world positions, so the values beside them must describe the world
        shape: a curvature of a mesh scaled by 3 is a third. Only the symmetric factor ``P`` of
        the polar decomposition ``M = R P`` of the world matrix's linear part changes anything
        (curvature and smoothing ignore rotations, mirrors and translations): the mesh is
        transformed by ``P`` and the object keeps ``R`` and its location. Objects that share a
        mesh at different scales get their own copy of it.

        Children keep their world transforms, as with Blender's Apply Scale: their parent inverse
        takes up the change of the matrix their parent gives them (an OBJECT or VERTEX_3 parent's
        loses its scale; a VERTEX parent's, its vertex's world position, stays). A scale that is
        animated (keyframes, drivers, NLA, its own or a parent's), or set by constraints (the
        object's own, or another object's that follows it), is left alone with a warning:
        applied, the animation or constraint would scale the mesh a second time (or the follower
        would lose the scale it copies).
        """
        import numpy as np

        followed = _constraint_targets(self.bpy)
        factors = {}
        for obj in objects:
            linear = np.array(obj.matrix_world, dtype=np.float64)[:3, :3]
            u, sigma, vt = np.linalg.svd(linear)
            stretch = vt.T @ np.diag(sigma) @ vt  # P: symmetric, positive
            if np.allclose(stretch, np.eye(3), rtol=0.0, atol=1e-9):
                continue
            held = _scale_held(obj, followed)
            if held:
                _warn(f"{path}: '{obj.name}': {held}, so it is not applied to the mesh: "
                      "its values describe the mesh at scale 1, its outputs are at its world scale")
                continue
            factors[obj.name] = (stretch, u @ vt)
        if not factors:
            return
        changed = [obj for obj in objects if obj.name in factors]
        placed = {obj.name: obj for obj in changed if obj.parent is not None}
        placed.update((child.name, child) for obj in changed for child in obj.children)
        probes = self._parent_probes(list(placed.values()))
        try:
            self._apply_factors(objects, changed, factors, probes)
        finally:
            for probe, _ in probes.values():
                self.bpy.data.objects.remove(probe)

    def _parent_probes(self, objects):
        """``{object name: (probe, parent matrix now)}``: an empty parented as each child is (same
        parent, type, vertices, bone) at the identity, whose world matrix is the matrix the child's
        parent gives it. Blender computes that matrix differently per parent type: an OBJECT
        parent gives its world matrix, a VERTEX parent only its vertex's world position, a
        VERTEX_3 parent its world matrix turned to its triangle; a probe reads it for each."""
        import numpy as np

        bpy = self.bpy
        probes = {}
        for child in objects:
            probe = bpy.data.objects.new(".lapis parent probe", None)
            bpy.context.scene.collection.objects.link(probe)
            probe.parent = child.parent
            try:
                probe.parent_type = child.parent_type
            except TypeError:  # (a type this parent cannot have, from an old file: Blender uses OBJECT)
                pass
            if child.parent_type in ("VERTEX", "VERTEX_3"):
                probe.parent_vertices = child.parent_vertices
            if child.parent_type == "BONE":
                probe.parent_bone = child.parent_bone
            probes[child.name] = (probe, None)
        bpy.context.view_layer.update()
        return {name: (probe, np.array(probe.matrix_world, dtype=np.float64))
                for name, (probe, _) in probes.items()}

    def _apply_factors(self, objects, changed, factors, probes):
        import numpy as np
        from mathutils import Matrix

        by_mesh = {}
        for obj in objects:
            by_mesh.setdefault(obj.data.name, []).append(obj)
        world = {obj.name: np.array(obj.matrix_world, dtype=np.float64) for obj in objects}

        def stretch_mesh(mesh, stretch):
            transform = np.eye(4)
            transform[:3, :3] = stretch
            mesh.transform(Matrix(transform.tolist()), shape_keys=True)  # (the keys are positions too)
            mesh.update()

        for users in by_mesh.values():
            scaled = [o for o in users if o.name in factors]
            if not scaled:
                continue
            first = factors[scaled[0].name][0]
            if len(scaled) == len(users) and all(np.allclose(factors[o.name][0], first, atol=1e-9) for o in scaled):
                stretch_mesh(scaled[0].data, first)  # one mesh, one scale: once
                continue
            for obj in scaled:  # shared at other scales: each object its own copy
                obj.data = obj.data.copy()
                stretch_mesh(obj.data, factors[obj.name][0])
        # Parents first, one generation at a time: setting a child's world matrix reads its
        # parent's, which the view layer's update brings up to date.
        def depth(obj):
            return len(list(_ancestors(obj)))

        view_layer = self.bpy.context.view_layer
        for level in sorted({depth(obj) for obj in changed}):
            at_level = [o for o in changed if depth(o) == level]
            for obj in at_level:
                kept = world[obj.name].copy()
                kept[:3, :3] = factors[obj.name][1]
                # (Blender's matrix_world setter reads a vertex parent's position from an evaluated
                # mesh it may not have at hand, and takes it as 0: the child's place doubled)
                parent = np.array(probes[obj.name][0].matrix_world, dtype=np.float64) \
                    @ np.array(obj.matrix_parent_inverse, dtype=np.float64) if obj.name in probes else None
                if parent is None or abs(np.linalg.det(parent[:3, :3])) < 1e-12:
                    obj.matrix_world = Matrix(kept.tolist())
                else:
                    obj.matrix_basis = Matrix((np.linalg.inv(parent) @ kept).tolist())
            view_layer.update()
            for obj in at_level:
                # (meshes, empties, curves, ...: each stays where it was, whatever its parent type)
                for child in [c for c in obj.children if c.name in probes]:
                    probe, before = probes[child.name]
                    after = np.array(probe.matrix_world, dtype=np.float64)
                    if abs(np.linalg.det(after[:3, :3])) < 1e-12:
                        continue  # (a flat parent matrix: no inverse to take the change up with)
                    shift = Matrix((np.linalg.inv(after) @ before).tolist())
                    child.matrix_parent_inverse = shift @ child.matrix_parent_inverse
            view_layer.update()

    # ---- steps
    def drop_stale(self, objects):
        """Remove value attributes (and their colors) that no longer describe the moved mesh."""
        dropped = set()
        for mesh in {o.data for o in objects}:
            for name in VALUE_ATTRIBUTES:
                # (a Lapis PLY read back has its colors as float properties, one per channel)
                for attr_name in (name, name + "_color") + tuple(f"{name}_color_{c}" for c in "rgba"):
                    attr = mesh.attributes.get(attr_name)  # by name: 4.2 references go stale
                    if attr is not None:
                        mesh.attributes.remove(attr)
                        if attr_name == name:
                            dropped.add(name)
        for name in dropped:
            self.with_modifiers.pop(name, None)
        return sorted(dropped)

    def run_step(self, index, step, path, objects):
        op = getattr(self.bpy.ops.mesh, step.operator)
        start = time.perf_counter()
        try:
            with _blender_output(path):  # (the traceback Blender prints when an operator fails)
                result = op(**step.params)
        except RuntimeError as error:
            raise BatchError(f"{path}: step {index} ({step.describe()}) failed: {_blender_message(error)}") \
                from None
        except TypeError as error:  # a property the operator lost since the table was written
            raise BatchError(f"{path}: step {index} ({step.describe()}): {error}", EXIT_USAGE) from None
        if "FINISHED" not in result:
            raise BatchError(f"{path}: step {index} ({step.describe()}) did not finish: {sorted(result)}")
        seconds = time.perf_counter() - start
        if step.measures:
            written = PRINCIPAL_ATTRIBUTES if step.name == "principal" else (step.value_attribute(),)
            for name in written:
                self.with_modifiers[name] = bool(step.params.get("use_evaluated"))
        n = sum(len(o.data.vertices) for o in {o.data: o for o in objects}.values())
        detail = f"{n:,} vertices"
        name = step.value_attribute()
        if name and all(_is_point_float(o.data, name) for o in objects):
            import numpy as np

            values = np.concatenate([point_values(o.data, name) for o in objects])
            detail += f", {name} {values.min():.4g} to {values.max():.4g}"
        return seconds, detail

    # ---- writing
    def outputs(self, inp, objects, label=None):
        """``[(final path, writer(temp path))]`` for one input, named ``<stem>[.<label>].*``."""
        plan = self.plan
        stem = plan.base_name(inp.path) + (f".{label}" if label else "")
        folder = plan.folder(inp)
        items = []
        safe_names = _unique_safe_names([obj.name for obj in objects])
        evaluated = self.describes_modifiers(inp.path, objects)
        if plan.out_file and label:
            ext = os.path.splitext(plan.out_file)[1]
            items.append((os.path.join(folder, stem + ext),
                          lambda tmp, f=plan.formats[0]: self.write_mesh(f, tmp, objects, evaluated)))
        elif plan.out_file:
            fmt = plan.formats[0]
            items.append((plan.out_file, lambda tmp, f=fmt: self.write_mesh(f, tmp, objects, evaluated)))
        for fmt in ([] if plan.out_file else plan.formats):
            if fmt == "ply" and len(objects) > 1:
                for obj in objects:
                    items.append((os.path.join(folder, f"{stem}.{safe_names[obj.name]}.ply"),
                                  lambda tmp, o=obj: self.write_mesh("ply", tmp, [o], evaluated)))
            else:
                items.append((os.path.join(folder, f"{stem}.{fmt}"),
                              lambda tmp, f=fmt: self.write_mesh(f, tmp, objects, evaluated)))
        if plan.values:
            for obj in objects:
                base = stem if len(objects) == 1 else f"{stem}.{safe_names[obj.name]}"
                columns = self.value_columns(obj, evaluated)
                if "npy" in plan.values:
                    items.append((os.path.join(folder, f"{base}.positions.npy"),
                                  lambda tmp, c=columns: _save_npy(tmp, c["positions"])))
                    for name in columns["values"]:
                        items.append((os.path.join(folder, f"{base}.{name}.npy"),
                                      lambda tmp, c=columns, k=name: _save_npy(tmp, c["values"][k])))
                if "csv" in plan.values:
                    items.append((os.path.join(folder, f"{base}.csv"),
                                  lambda tmp, c=columns: _save_csv(tmp, c)))
        return items

    def describes_modifiers(self, path, objects):
        """True when the outputs should be the evaluated meshes (modifiers, shape keys): every
        value on them was computed with use_evaluated=1, so the positions beside them must be those
        it measured. Values of both kinds in one output cannot both match: warned, the base mesh
        is written."""
        present = [name for name in VALUE_ATTRIBUTES if any(_is_point_float(o.data, name) for o in objects)]
        with_them = [name for name in present if self.with_modifiers.get(name)]
        if not with_them or not any(self._evaluated_differs(obj) for obj in objects):
            return False  # (evaluated or not is the same mesh)
        if len(with_them) < len(present):
            without = [name for name in present if name not in with_them]
            _warn(f"{path}: {', '.join(with_them)} describe the evaluated mesh (use_evaluated=1: its modifiers "
                  f"and shape keys applied) but {', '.join(without)} the base mesh; the positions written are "
                  "the base mesh's (compute all with the same use_evaluated, or save between them)")
            return False
        return True

    def _evaluated_differs(self, obj):
        """True when ``obj``'s evaluated mesh is not its base mesh: not only modifiers change it
        (shape keys at a value, ...), so the positions are compared."""
        import numpy as np

        if len(obj.modifiers):
            return True
        mesh = obj.data
        if mesh.shape_keys is None:
            return False
        shown = obj.evaluated_get(self.bpy.context.evaluated_depsgraph_get())
        evaluated = shown.to_mesh()
        try:
            n = len(mesh.vertices)
            if len(evaluated.vertices) != n:
                return True
            base, moved = np.empty(3 * n, dtype=np.float32), np.empty(3 * n, dtype=np.float32)
            mesh.vertices.foreach_get("co", base)
            evaluated.vertices.foreach_get("co", moved)
            return not np.array_equal(base, moved)
        finally:
            shown.to_mesh_clear()

    def value_columns(self, obj, evaluated=False):
        """Positions (world, float32) and the value attributes of ``obj``; ``evaluated``: the
        positions of the mesh with its modifiers (use_evaluated kept the vertex count)."""
        import numpy as np

        mesh = obj.data
        n = len(mesh.vertices)
        co = np.empty(3 * n, dtype=np.float32)
        if evaluated:
            shown = obj.evaluated_get(self.bpy.context.evaluated_depsgraph_get())
            with_modifiers = shown.to_mesh()
            try:
                if len(with_modifiers.vertices) != n:
                    raise BatchError(f"'{obj.name}': its modifiers change the vertex count "
                                     f"({n:,} -> {len(with_modifiers.vertices):,}): the values have no "
                                     "positions to go with")
                with_modifiers.vertices.foreach_get("co", co)
            finally:
                shown.to_mesh_clear()
        else:
            mesh.vertices.foreach_get("co", co)
        matrix = np.array(obj.matrix_world, dtype=np.float64)
        world = co.reshape(n, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
        values = {name: point_values(mesh, name) for name in VALUE_ATTRIBUTES if _is_point_float(mesh, name)}
        return {"positions": world.astype(np.float32), "values": values}

    def write_mesh(self, fmt, tmp, objects, evaluated=False):
        bpy = self.bpy
        view_layer = bpy.context.view_layer
        selected = [o for o in view_layer.objects if o.select_get()]
        for obj in selected:
            obj.select_set(False)
        for obj in objects:
            obj.select_set(True)
        try:
            with _blender_output(self.current_input):
                self._export(fmt, tmp, objects, evaluated)
            if fmt in ("ply", "obj") and os.path.isfile(tmp):
                # (first: a file cut short in its header lacks every property _check_ply looks for)
                _check_complete(fmt, tmp, _mesh_counts(bpy, objects, evaluated))
                if fmt == "ply":
                    _check_ply(tmp, objects)
        except RuntimeError as error:
            raise BatchError(f"cannot write {fmt.upper()}: {_blender_message(error)}") from None
        finally:
            for obj in objects:
                obj.select_set(False)
            for obj in selected:
                obj.select_set(True)

    def _export(self, fmt, tmp, objects, evaluated=False):
        """Blender's exporter for ``fmt``, on the selected ``objects``, without modifiers unless
        ``evaluated`` (the values describe the meshes with them: :meth:`describes_modifiers`).

        The OBJ exporter turns Blender's Z-up into OBJ's Y-up by default, which undoes the
        importer's turn for an OBJ input; any other input is Z-up as read, and is written as it is
        (an STL or PLY scan keeps its coordinates, as its CSV has them)."""
        ops = self.bpy.ops.wm
        if fmt == "ply":
            ops.ply_export(filepath=tmp, export_selected_objects=True, apply_modifiers=evaluated,
                           export_uv=False, export_normals=False, export_attributes=True,
                           export_colors="SRGB", export_triangulated_mesh=False)
        elif fmt == "obj":
            axes = {} if self.source_format == ".obj" else {"forward_axis": "Y", "up_axis": "Z"}
            ops.obj_export(filepath=tmp, export_selected_objects=True, apply_modifiers=evaluated,
                           export_colors=True, export_materials=False, **axes)
        elif fmt == "blend":
            with self.shown.as_in_the_file():  # (hidden objects and collections stay hidden there)
                ops.save_as_mainfile(filepath=tmp, copy=True, check_existing=False)


#: Blender's OBJ import turn, OBJ (x, y, z) -> Blender (x, -z, y), as exact numbers.
_OBJ_TO_BLENDER = ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def _exact_obj_rotation(bpy):
    """Move the OBJ importer's turn from each mesh object's rotation into its vertices, exactly.

    The importer leaves the file's coordinates in the mesh and rotates the object by 90 degrees,
    a matrix whose cos(90) is 4e-8, not 0: the world positions the outputs hold got that noise
    (``v 0 0 1`` became ``0, -1, 7.5e-08``). A permutation with signs rounds nothing."""
    import numpy as np
    from mathutils import Matrix

    turn = np.array(_OBJ_TO_BLENDER)
    for obj in bpy.context.scene.objects:
        if obj.type == "MESH" and obj.parent is None and \
                np.allclose(np.array(obj.matrix_world, dtype=np.float64), turn, rtol=0.0, atol=1e-6):
            obj.data.transform(Matrix(_OBJ_TO_BLENDER))
            obj.matrix_world = Matrix.Identity(4)
    bpy.context.view_layer.update()


def _open_session(plan, log):
    try:
        return Session(plan, log)
    except ImportError as error:
        raise BatchError(f"cannot import Blender's Python API ({error}): run inside Blender "
                         "(blender --background --python ...) or install the bpy module") from None


def run_input(session, plan, inp, outputs, log, stats=None):
    """Read one input, run every step on it, and stage its outputs. ``stats`` gets ``vertices``."""
    path = inp.path
    start = time.perf_counter()
    objects = session.load(path)
    n = sum(len(o.data.vertices) for o in objects)
    if stats is not None:
        stats["vertices"] = n
        if session.dropped_vertices:
            stats["dropped_vertices"] = session.dropped_vertices
    log(f"lapis: {path}: {len(objects)} mesh object{'s' if len(objects) != 1 else ''}, "
        f"{n:,} vertices, read in {time.perf_counter() - start:.2f} s")
    for index, step in enumerate(plan.steps, 1):
        head = f"[{index}/{len(plan.steps)}] {step.describe()}"
        start = time.perf_counter()
        if step.name == "save":
            staged = outputs.stage(session.outputs(inp, objects, step.params["label"]), path)
            log(f"{head}: {time.perf_counter() - start:.2f} s ({staged} file{'s' if staged != 1 else ''})")
            continue
        if step.name == "reload":
            objects = session.load(path)
            log(f"{head}: {time.perf_counter() - start:.2f} s ({path} read again)")
            continue
        dropped = [] if step.measures else session.drop_stale(objects)
        seconds, detail = session.run_step(index, step, path, objects)
        log(f"{head}: {seconds:.2f} s ({detail})")
        if dropped:
            log(f"  note: removed {', '.join(dropped)}: step {index} moves the vertices, so the values "
                "would be stale (compute curvature after it, or add a save step before it)")
    if not plan.steps or plan.steps[-1].name != "save":
        outputs.stage(session.outputs(inp, objects), path)


def process_one(session, plan, inp, log, claims):
    """One input as its own transaction: ``{status, vertices, seconds, outputs, error}``.
    Its outputs are renamed into place only when everything succeeded; never raises a BatchError.
    ``claims``: the run's :class:`outputs.Claims`, shared by all its inputs. After a commit SIGTERM and
    SIGINT stay held: the caller keeps the record, then calls :func:`signals._honour_held_signal`."""
    outputs = Outputs(claims)
    stats = {}
    start = time.perf_counter()
    record = {"input": inp.path, "status": "FAILED", "vertices": None, "outputs": [], "error": None}
    try:
        run_input(session, plan, inp, outputs, log, stats)
        record["outputs"] = outputs.commit(log, hold=True)  # (the caller honors a held signal)
        record["status"] = "ok"
    except BatchError as error:
        record["error"] = str(error)
    except Exception as error:  # a bug: this input fails, the others go on
        if os.environ.get("LAPIS_DEBUG"):
            raise
        record["error"] = f"{inp.path}: internal error: {type(error).__name__}: {error}"
    finally:
        outputs.discard()
    record["vertices"] = stats.get("vertices")
    if stats.get("dropped_vertices"):
        record["dropped_vertices"] = stats["dropped_vertices"]
    record["seconds"] = time.perf_counter() - start
    return record

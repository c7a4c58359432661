"""``mesh.lapis_enhance_live``: drag α in the sidebar and watch the enhancement follow.

Smooths once, then a modal loop re-blends ``x_out + α (x_in − x_out)``
whenever the panel's Live Alpha changes (about 30 checks per second). Live Alpha
is a window-manager property: dragging it adds nothing to the undo history.
Enter or the panel's Apply button keeps the result as one undo step (and sets
the scene's α to it); Esc or Cancel puts the mesh back exactly as it was.
Called with EXEC_DEFAULT (scripts), it applies the given α once, like
``mesh.lapis_enhance``.
"""

import bpy
from bpy.props import EnumProperty

from ..blender.live import LiveEnhancement, MeshChanged
from ..properties import (METHOD_ITEMS, alpha_property, clamp_weights_property, invert_vertex_group_property,
                          iterations_property, step_property, vertex_group_property)
from .common import (SMOOTHING_PREPARATIONS, LapisOperatorMixin, describe, load_targets, plural, report_summary,
                     reusing_memory, typed, warn)
from .curvature import ShownCurvature, recompute_shown_curvature
from .smooth import (ENHANCE_CHANGE, METHOD_LABEL, flip_advice, mirror_note, smooth_targets, stale_values_note,
                     write_all)

#: The running session (one at a time), so the panel can show it and ask it to stop.
_session = {"operator": None}


def live_running():
    return _session["operator"] is not None


def forget_live_session():
    """Drop the running session without touching any mesh (a new file replaced them all)."""
    _session["operator"] = None


def cancel_live_session():
    """Lapis is being disabled: end a running session as Esc would (mesh restored, timer removed).
    Blender frees the modal handler of an unregistered operator without calling its ``cancel``,
    which would leave the mesh at the last α without an undo step and, after enabling Lapis
    again, every button disabled by a session nothing drives."""
    operator = _session["operator"]
    if operator is None:
        return
    try:
        operator._stop(bpy.context)
        operator._restore(bpy.context)
    except Exception:  # (its meshes or window gone): nothing left to restore
        pass
    finally:
        _session["operator"] = None


class MESH_OT_lapis_enhance_live(LapisOperatorMixin, bpy.types.Operator):
    """Enhance interactively: drag Live Alpha in the Lapis panel; Enter applies, Esc cancels"""

    bl_idname = "mesh.lapis_enhance_live"
    bl_label = "Lapis Live Enhance"

    method: EnumProperty(name="Method", items=METHOD_ITEMS, default="COTAN",
                         description="The smoothing the mesh is enhanced against (x* = x_out + alpha (x_in - x_out))")
    iterations: iterations_property()
    alpha: alpha_property()
    step: step_property()
    clamp_weights: clamp_weights_property()
    vertex_group: vertex_group_property()
    invert_vertex_group: invert_vertex_group_property()

    def _prepare(self, context):
        targets = load_targets(self, context, need_selection=True,
                               prepare=SMOOTHING_PREPARATIONS.get(self.method, ()))
        if targets is None:
            return None
        smoothed = smooth_targets(self, context, targets, self.method, self.iterations, typed(self.step),
                                  self.clamp_weights)
        if smoothed is None:
            return None
        return LiveEnhancement(targets, smoothed)

    def _finish(self, context, session, alpha):
        try:
            session.follow_modes()  # (Tab since the last update)
            results = session.positions(alpha)
        except ValueError as error:
            session.restore()
            self.report({"ERROR"}, f"{error} (mesh left unchanged)")
            return {"CANCELLED"}
        # The mesh shows the last α the timer saw, not the positions read: write every vertex
        # smoothing moved (an α of 1 would otherwise write nothing and leave that last α).
        flipped = write_all(self, session.targets, results, changed=session.moved)
        if flipped is None:
            session.restore()
            return {"CANCELLED"}
        self.alpha = alpha
        current = ()
        if getattr(self, "recoloured", None) is not None:  # the shown curvature followed α: at this one too
            recompute_shown_curvature(context, session.targets, results)
            current = (context.scene.lapis.legend_attribute,)
        report_summary(self, {"WARNING"} if flipped else {"INFO"},
                             f"Enhanced {describe(session.targets, selection=True)} ({METHOD_LABEL[self.method]}, "
                             f"{plural(self.iterations, 'iteration')}, alpha {alpha:g})"
                             + mirror_note(session.targets) + flip_advice(flipped, session.targets, ENHANCE_CHANGE)
                             + stale_values_note(context, session.targets, current))
        return {"FINISHED"}

    @reusing_memory
    def execute(self, context):
        session = self._prepare(context)
        if session is None:
            return {"CANCELLED"}
        return self._finish(context, session, typed(self.alpha))

    @reusing_memory
    def invoke(self, context, event):
        if live_running():
            self.report({"ERROR"}, "A live enhancement is already running: apply or cancel it first")
            return {"CANCELLED"}
        if not self._begin(context):
            return {"CANCELLED"}
        context.window_manager.modal_handler_add(self)
        report_summary(self, {"INFO"},
                       "Live enhancement: drag Live Alpha in the Lapis panel; Enter applies, Esc cancels")
        return {"RUNNING_MODAL"}

    def _begin(self, context):
        """Smooth, start the timer and take the session's place; False when refused."""
        self.session = self._prepare(context)
        if self.session is None:
            return False
        context.scene.lapis.live_request = "NONE"
        wm = context.window_manager
        wm.lapis_live_alpha = self.alpha
        self.last_alpha = None
        self.recoloured = None  # the shown curvature before it followed α: put back on Cancel
        self.timer = wm.event_timer_add(1.0 / 30.0, window=context.window)
        _session["operator"] = self
        return True

    def _stop(self, context):
        try:
            context.window_manager.event_timer_remove(self.timer)
        except (ReferenceError, ValueError):  # the window is gone
            pass
        _session["operator"] = None
        try:
            context.scene.lapis.live_request = "NONE"
        except (AttributeError, ReferenceError):
            pass

    def _restore(self, context):
        self.session.restore()
        if self.recoloured is not None:
            self.recoloured.restore(context, self.session.targets)

    def cancel(self, context):
        # Blender ends the loop itself (a file is loaded, the window closes): its meshes are
        # going away, so nothing is written back.
        self._stop(context)

    def modal(self, context, event):
        try:
            return self._modal(context, event)
        except ReferenceError:
            # The meshes were replaced under the session (an undo step, a file loaded): the
            # original positions no longer belong to anything; stop without writing.
            self._stop(context)
            self.report({"WARNING"}, "Live enhancement stopped: the mesh was replaced (undo or a loaded file)")
            return {"CANCELLED"}
        except MeshChanged as error:
            # A Blender tool (delete, subdivide, a modifier applied) changed the mesh meanwhile: the
            # cached positions no longer match its vertices; stop without writing anything more.
            self._stop(context)
            self.report({"WARNING"}, f"Live enhancement stopped: {error} meanwhile; the mesh is left as it is "
                                     "now (Ctrl+Z steps back through those changes)")
            return {"CANCELLED"}
        except Exception as error:  # never leave the session "running" with every Lapis button disabled
            self._stop(context)
            self.report({"ERROR"}, f"Live enhancement stopped by an unexpected error ({error}); the mesh is left as "
                                   "it is now (Ctrl+Z steps back)")
            return {"CANCELLED"}

    def _modal(self, context, event):
        settings = context.scene.lapis
        alpha = context.window_manager.lapis_live_alpha
        if event.type in {"RET", "NUMPAD_ENTER"} and event.value == "PRESS" or settings.live_request == "APPLY":
            self._stop(context)
            result = self._finish(context, self.session, typed(alpha))
            if result == {"FINISHED"}:
                settings.alpha = alpha  # the next Enhance starts from the α found here (in this undo step)
            return result
        if event.type == "ESC" and event.value == "PRESS" or settings.live_request == "CANCEL":
            self._stop(context)
            self._restore(context)
            self.report({"INFO"}, "Live enhancement canceled: mesh restored")
            return {"CANCELLED"}
        if event.type == "TIMER" and alpha != self.last_alpha:
            try:
                blended = self.session.apply(typed(alpha))
                if settings.live_curvature:
                    if self.recoloured is None:
                        self.recoloured = ShownCurvature(context, self.session.targets)
                    recompute_shown_curvature(context, self.session.targets, blended)
            except ValueError as error:
                warn(self, str(error))
            self.last_alpha = alpha
            for area in context.screen.areas if context.screen else ():
                if area.type == "VIEW_3D":
                    area.tag_redraw()
        return {"PASS_THROUGH"}


class MESH_OT_lapis_enhance_live_stop(bpy.types.Operator):
    """Apply or cancel the running live enhancement"""

    bl_idname = "mesh.lapis_enhance_live_stop"
    bl_label = "Stop Live Enhance"
    bl_options = {"INTERNAL"}

    action: EnumProperty(items=(("APPLY", "Apply", "Keep the enhanced mesh"),
                                ("CANCEL", "Cancel", "Restore the mesh")))

    @classmethod
    def poll(cls, context):
        return live_running()

    def execute(self, context):
        context.scene.lapis.live_request = self.action
        return {"FINISHED"}

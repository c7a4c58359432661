"""``mesh.lapis_enhance_repair``: alternate enhancement and uniform smoothing (the exercise's Figure 7)."""

import bpy
from bpy.props import EnumProperty, IntProperty

from ..blender.mesh_io import mirrored
from ..core.enhancement import enhance_and_repair
from ..core.quality import flipped_triangles
from ..properties import (METHOD_ITEMS, alpha_property, clamp_weights_property, invert_vertex_group_property,
                          iterations_property, step_property, vertex_group_property)
from .common import (SMOOTHING_PREPARATIONS, LapisOperatorMixin, Progress, describe, directions, duration,
                     load_targets, plural, report_summary, reusing_memory, typed)
from .smooth import (draw_vertex_group, fixed_advice, idle_setting, mirror_note, stale_values_note, unmoved_note,
                     vertex_weights, write_all)


class MESH_OT_lapis_enhance_repair(LapisOperatorMixin, bpy.types.Operator):
    """Enhance, then repair flipped triangles with a few uniform smoothing iterations; repeat"""

    bl_idname = "mesh.lapis_enhance_repair"
    bl_label = "Lapis Enhance and Repair"

    rounds: IntProperty(name="Rounds", default=2, min=1, soft_max=10, max=100,
                        description="How many times to enhance and repair")
    method: EnumProperty(name="Method", items=METHOD_ITEMS, default="COTAN",
                         description="The smoothing the mesh is enhanced against (x* = x_out + alpha (x_in - x_out))")
    iterations: iterations_property()
    alpha: alpha_property()
    step: step_property()
    clamp_weights: clamp_weights_property()
    repair_iterations: IntProperty(name="Repair Iterations", default=3, min=0, max=1000,
                                   description="Uniform smoothing iterations after each enhancement")
    max_extra_repair: IntProperty(name="Extra Repair", default=20, min=0, max=1000,
                                  description="More single uniform iterations allowed while triangles stay "
                                              "flipped; a round that cannot be repaired is undone and stops")
    vertex_group: vertex_group_property()
    invert_vertex_group: invert_vertex_group_property()

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        for name in ("rounds", "method", "iterations", "alpha", "step", "repair_iterations", "max_extra_repair"):
            layout.prop(self, name)
        if self.method == "COTAN":
            layout.prop(self, "clamp_weights")
        draw_vertex_group(layout, self, context)

    @reusing_memory
    def execute(self, context):
        start = self.clock()
        targets = load_targets(self, context, need_selection=True,
                               prepare=("uniform_plan",) + SMOOTHING_PREPARATIONS[self.method])
        if targets is None:
            return {"CANCELLED"}
        weights = [vertex_weights(self, data) for data in targets]
        if any(w is False for w in weights):
            return {"CANCELLED"}
        progress = Progress(context, self.rounds * len(targets), "Lapis enhance and repair (rounds)")
        results, stops, unchanged = [], [], []
        try:
            for k, (data, w) in enumerate(zip(targets, weights)):
                try:
                    out, log = enhance_and_repair(
                        data.positions, data.topology, self.rounds, self.method, self.iterations,
                        typed(self.alpha), typed(self.step), self.repair_iterations, self.max_extra_repair, w,
                        progress.callback(k * self.rounds), clamp_weights=self.clamp_weights)
                except ValueError as error:
                    self.report({"ERROR"}, f"'{data.object.name}': {error} (mesh left unchanged)")
                    return {"CANCELLED"}
                results.append(out)
                if log and not log[-1]["kept"]:
                    last = log[-1]
                    used = last["repair_iterations"]
                    extra = used - self.repair_iterations
                    stop = (f"'{data.object.name}' round {last['round']}: "
                            f"{plural(last['flipped_after_repair'], 'triangle')} still flipped after "
                            f"{plural(used, 'uniform iteration')}"
                            + (f" ({self.repair_iterations}, then {extra} of Extra Repair)" if extra > 0 else "")
                            + ", so that round was undone")
                    if not any(entry["kept"] for entry in log):
                        stop += ": no round kept, the mesh is unchanged"
                        unchanged.append(data.object.name)
                    stops.append(stop)
        finally:
            progress.end()
        if write_all(self, targets, results, count_flips=False) is None:  # (the rounds counted their own)
            return {"CANCELLED"}
        settings_text = f"({plural(self.rounds, 'round')}, alpha {typed(self.alpha):g})"
        if len(unchanged) == len(targets):  # (the outcome first: the details run past a status bar)
            message = f"Nothing changed: {describe(targets, selection=True)} not enhanced {settings_text}"
        else:
            message = (f"Enhanced and repaired {describe(targets, selection=True)} in {duration(self.clock() - start)} "
                       f"{settings_text}")
        stuck = fixed_advice(targets)
        # (The repair's uniform iterations take the Step too: with one, the enhancement moving
        # nothing is not enough.)
        idle = idle_setting(1, typed(self.step))
        if idle is None and self.repair_iterations == 0:
            idle = idle_setting(self.iterations, alpha=typed(self.alpha))
            idle = idle and idle + ", and 0 repair iterations"
        message += (mirror_note(targets) + stuck + ("" if unchanged else unmoved_note(targets, stuck, idle))
                    + stale_values_note(context, targets))
        # The repair checked the selection's own result; X Mirror's partners, put at their images
        # afterwards, can fold triangles where the two sides meet.
        folds = ""
        if any(d.mirror_followed for d in targets):
            # (triangles flipped in the mesh written and not in the selection's own result)
            extra = sum(int((flipped_triangles(d.positions, mirrored(d, r), d.topology)
                             & ~flipped_triangles(d.positions, r, d.topology)).sum())
                        for d, r in zip(targets, results) if d.mirror_followed)
            if extra > 0:
                folds = (f"; {plural(extra, 'triangle')} flipped where the X Mirror partners "
                         "meet the selection (select across the mirror plane, or "
                         + directions("turn X Mirror off", "set the mesh's use_mirror_x to False") + ")")
        message += folds
        if stops:
            # (not "more repair iterations": uniform iterations turn slivers over by themselves too,
            # so more of them can leave more flipped)
            report_summary(self, {"WARNING"}, message + "; stopped early: " + "; ".join(stops)
                                 + ". Try a smaller alpha")
        else:
            report_summary(self, {"WARNING"} if folds or stuck else {"INFO"}, message)
        return {"FINISHED"}

"""Scene settings shared by the sidebar's buttons, and the color legend of the last curvature."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, StringProperty

AREA_ITEMS = (
    ("BARYCENTRIC", "Barycentric", "One third of the incident triangle areas (the textbook definition)"),
    ("VORONOI", "Mixed Voronoi", "Mixed Voronoi area (Meyer et al. 2003): more accurate on irregular meshes"),
)
METHOD_ITEMS = (
    ("UNIFORM", "Uniform", "Uniform Laplacian smoothing, x' = x + Step (neighbors' average - x) per iteration: moves "
                           "vertices along the surface too and evens out triangles"),
    ("COTAN", "Laplace-Beltrami", "Laplace-Beltrami smoothing, x' = x + Step (cotan-weighted neighbors' average - x), "
                                  "weights recomputed every iteration: moves vertices mostly along the normal"),
)
SMOOTH_METHOD_ITEMS = METHOD_ITEMS + (
    ("TAUBIN", "Taubin", "Taubin smoothing: a shrinking Step and an inflating step (set by Pass Band) in turn, "
                         "almost no shrinkage"),
    ("IMPLICIT", "Implicit", "Implicit (backward Euler) Laplace-Beltrami smoothing: Solver Steps of Time Step, "
                             "large and stable"),
)
TAUBIN_LAPLACIAN_ITEMS = (
    ("UNIFORM", "Uniform", "Taubin steps along the uniform Laplacian"),
    ("COTAN", "Laplace-Beltrami", "Taubin steps along the cotan-normalized Laplace-Beltrami operator"),
)
KIND_ITEMS = (
    ("UNIFORM_MEAN", "Uniform Laplacian", "Uniform mean curvature H_U = |L_U| / 2, from the uniform Laplacian L_U "
                                          "(a length; it depends on the triangulation)"),
    ("MEAN", "Laplace-Beltrami", "Mean curvature H = |L_B| / 2, from the Laplace-Beltrami operator L_B (1/length; a "
                                 "sphere of radius r has H = 1/r)"),
    ("GAUSSIAN", "Gaussian", "Gaussian curvature K = (2 pi - angle sum) / area (1/length squared; 1/r² on a sphere)"),
)
RANGE_ITEMS = (
    ("PERCENTILE", "Percentile", "Clamp to a percentile range of the values (5 %-95 % by default), so a few outliers "
                                 "do not wash the colors out"),
    ("MANUAL", "Manual", "Clamp to a fixed minimum and maximum"),
)
LEGEND_SWATCHES = 7


def item_description(items, identifier):
    """The tooltip of ``identifier`` among an EnumProperty's ``items`` ("" if it is not one)."""
    return next((description for key, _, description in items if key == identifier), "")


def iterations_property(default=10):
    return IntProperty(name="Iterations", description="Number of smoothing iterations (implicit smoothing: its "
                       "Solver Steps, each a linear solve)",
                       default=default, min=0, soft_max=100, max=100000)


def step_property():
    return FloatProperty(name="Step", description="Step size (lambda) of each smoothing iteration: the share of "
                         "the way to the neighbors' average a vertex moves",
                         default=0.5, min=0.0, max=1.0)


def alpha_property(name="Alpha"):
    return FloatProperty(name=name, description="How strongly detail is exaggerated: 1 leaves the mesh as it is, "
                         "1.5-2.5 looks natural, from about 3 creases fold; below 1 (type it in) it blends towards the "
                         "smoothed mesh. x* = x_out + alpha (x_in - x_out)",
                         default=2.0, min=0.0, soft_min=1.0, soft_max=5.0, max=1000.0)


def clamp_weights_property():
    return BoolProperty(name="Clamp Weights", default=False,
                        description="Laplace-Beltrami only: use max(w_ij, 0) for each cotan edge weight. Obtuse and "
                                    "sliver triangles give negative weights; off (the textbook definition) uses "
                                    "them as they are")


def vertex_group_property():
    return StringProperty(name="Vertex Group", default="",
                          description="Scale each vertex's step by its weight in this group (0 pins, 1 moves fully)")


def invert_vertex_group_property():
    return BoolProperty(name="Invert", default=False, description="Use 1 - weight: the group marks what stays")


def pass_band_property():
    return FloatProperty(name="Pass Band", default=0.1, min=0.001, max=0.99,
                         description="Taubin's pass-band frequency: detail coarser than it is kept. It sets the "
                                     "inflating step mu = 1 / (Pass Band - 1/Step); 0.01-0.1 is usual")


def time_step_property():
    return FloatProperty(name="Time Step", default=1.0, min=1e-6, soft_max=100.0, max=1e6,
                         description="Implicit smoothing: how far each Solver Step goes, in units of the squared "
                                     "mean edge length (scale-independent; at first about 8 explicit iterations "
                                     "per unit, faster as the mesh shrinks)")


def range_mode_property():
    return EnumProperty(name="Color Range", items=RANGE_ITEMS, default="PERCENTILE",
                        description="The values the color map spans: a percentile range of them (5 %-95 % by "
                                    "default), or Min and Max as typed")


def percentile_property():
    return FloatProperty(name="Clamp %", default=5.0, min=0.0, max=49.0, subtype="PERCENTAGE",
                         description="Percent of values clamped at each end of the color range")


def range_min_property():
    return FloatProperty(name="Min", default=0.0, description="Value shown at the low end of the map")


def range_max_property():
    return FloatProperty(name="Max", default=1.0, description="Value shown at the high end of the map")


def preserve_volume_property():
    return BoolProperty(name="Preserve Volume", default=False,
                        description="Implicit smoothing: rescale about the centroid to keep the enclosed "
                                    "volume (closed, consistently oriented meshes only)")


#: Owner of the message-bus subscriptions below (cleared on unregister).
_RECOLOR_OWNER = object()
RECOLOR_PROPERTIES = ("range_mode", "percentile", "range_min", "range_max")


def _recolor():
    """Changing the color range in the sidebar recolors the shown values at once."""
    try:
        from .operators.curvature import recolor_from_settings

        recolor_from_settings(bpy.context)
    except Exception as error:  # a notification must never raise into the UI
        print(f"Lapis: could not recolor: {error}")


class LapisSettings(bpy.types.PropertyGroup):
    iterations: iterations_property()
    step: step_property()
    alpha: alpha_property()
    vertex_group: vertex_group_property()
    invert_vertex_group: invert_vertex_group_property()
    clamp_weights: clamp_weights_property()
    pass_band: pass_band_property()
    time_step: time_step_property()
    implicit_steps: IntProperty(name="Solver Steps", default=2, min=1, soft_max=20, max=1000,
                                description="Implicit smoothing: how many steps of Time Step the Implicit button "
                                            "takes (its own count, not Iterations: each step is a linear solve, "
                                            "seconds at a million vertices)")
    preserve_volume: preserve_volume_property()
    taubin_laplacian: EnumProperty(name="Taubin Laplacian", items=TAUBIN_LAPLACIAN_ITEMS, default="UNIFORM",
                                   description="The Laplacian of Taubin's two steps")
    method: EnumProperty(name="Method", items=METHOD_ITEMS, default="COTAN",
                         description="Live Enhance and Enhance and Repair: the smoothing they enhance against")
    rounds: IntProperty(name="Rounds", default=2, min=1, soft_max=10, max=100,
                        description="Enhance and Repair: how many times to enhance and repair")
    repair_iterations: IntProperty(name="Repair Iterations", default=3, min=0, max=1000,
                                   description="Enhance and Repair: uniform smoothing iterations after each enhancement")
    live_request: EnumProperty(name="Live Request", items=(("NONE", "None", ""), ("APPLY", "Apply", ""),
                                                          ("CANCEL", "Cancel", "")), default="NONE",
                               options={"HIDDEN", "SKIP_SAVE"})
    use_evaluated: BoolProperty(name="With Modifiers", default=False,
                                description="Compute curvature on the mesh with its modifiers applied")
    area: EnumProperty(name="Area", items=AREA_ITEMS, default="BARYCENTRIC",
                       description="Vertex area used by Laplace-Beltrami and Gaussian curvature")
    signed: BoolProperty(name="Signed", default=False,
                         description="Signed mean curvature: positive where convex with respect to the outward "
                                     "normal")
    range_mode: range_mode_property()
    percentile: percentile_property()
    range_min: range_min_property()
    range_max: range_max_property()
    live_curvature: BoolProperty(name="Live Curvature Colors", default=False,
                                 description="Live enhancement: recompute the shown curvature at every alpha "
                                             "(slower on big meshes)")
    # Legend of the last curvature computed in this scene (written by the operator).
    legend_attribute: StringProperty(name="Attribute", default="")
    legend_min: FloatProperty(name="Min")
    legend_max: FloatProperty(name="Max")
    legend_colormap: StringProperty(name="Color Map", default="")
    legend_undefined: IntProperty(name="Undefined", default=0)
    legend_histogram: StringProperty(name="Histogram", default="")
    legend_stale: BoolProperty(name="Stale", default=False,
                               description="A Lapis smoothing or enhancement moved the mesh after these values")
    legend_meshes: StringProperty(name="Meshes", default="", options={"HIDDEN"},
                                  description="The meshes the legend's values were computed on, one per line")
    legend_area: StringProperty(name="Area", default="",
                                description="The vertex area the shown curvature was computed with")


# Color swatches of the legend, low to high: one color property each so the panel can draw them.
for _i in range(LEGEND_SWATCHES):
    LapisSettings.__annotations__[f"legend_color_{_i}"] = FloatVectorProperty(
        name="", subtype="COLOR_GAMMA", size=3, min=0.0, max=1.0)

classes = (LapisSettings,)
_register, _unregister = bpy.utils.register_classes_factory(classes)


def _subscribe():
    # The message bus rather than property update callbacks: the bpy 4.2 module crashes at exit
    # once a registered property has had a Python update function, even after unregistering.
    bpy.msgbus.clear_by_owner(_RECOLOR_OWNER)
    for name in RECOLOR_PROPERTIES:
        bpy.msgbus.subscribe_rna(key=(LapisSettings, name), owner=_RECOLOR_OWNER, args=(), notify=_recolor)


@bpy.app.handlers.persistent
def _resubscribe_after_load(*_args):
    """Loading a file drops message-bus subscriptions: subscribe again."""
    _subscribe()


def register():
    _register()
    bpy.types.Scene.lapis = bpy.props.PointerProperty(type=LapisSettings)
    # The α a live enhancement follows: on the window manager, whose edits Blender does not put
    # in the undo history (each drag of a Scene property would add a step holding that α's mesh).
    bpy.types.WindowManager.lapis_live_alpha = alpha_property("Live Alpha")
    _subscribe()
    bpy.app.handlers.load_post.append(_resubscribe_after_load)


def unregister():
    if _resubscribe_after_load in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_resubscribe_after_load)
    bpy.msgbus.clear_by_owner(_RECOLOR_OWNER)
    del bpy.types.WindowManager.lapis_live_alpha
    del bpy.types.Scene.lapis
    _unregister()

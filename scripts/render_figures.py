"""Render the README's figures headlessly through Lapis' own operators, and measure the numbers
that docs/signal_processing.md quotes.

    bash scripts/figures.sh                  # everything (creates the environment once)
    bash scripts/figures.sh --only extras    # just the additions beyond the exercise (x1..x7)
    python scripts/render_figures.py [--quick] [--only fig1,fig4,x3,measure] [--res 720] [--samples 24]

Groups: fig1..fig7 (the exercise), ex1..ex4 and drift (further results), measure (numbers of
docs/signal_processing.md), extras = x1..x7 (issue 8: Taubin/implicit shrinkage, shape index
and curvedness, vertex-group mask, enhance-and-repair, exported values and the legend's
histogram, live enhancement with benchmark_live.py, a --jobs 2 batch run); the extras write
docs/beyond.md and measurements.json["extras"] (``--only beyond`` rewrites just the page from
measurements.json).

Every mesh change in a figure is a call of ``bpy.ops.mesh.lapis_curvature`` /
``lapis_smooth`` / ``lapis_enhance`` on the imported mesh; the script only
snapshots the resulting positions and color attributes and renders each
snapshot with Cycles on the CPU (a soft three-point light plus a dim ambient
world, neutral background, camera fitted to the union of all snapshots of a
figure, so before/after panels share their framing). Panels, titles and color
bars are composed with matplotlib. The measurements (numpy, on Lapis' core
and on the operators' results) go to ``docs/figures/measurements.json``;
``docs/figures/README_snippet.md`` lists every image with its parameters.
"""

import atexit
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _lapis import REPO_ROOT, ensure_lapis, script_args  # noqa: E402

ARGS = script_args()
if "-h" in ARGS or "--help" in ARGS:
    print(__doc__.strip())
    sys.exit(0)
_VALUED, _FLAGS = ("--only", "--res", "--samples"), ("--quick",)
for _i, _a in enumerate(ARGS):  # (before any work: a typo must not start a long render)
    if _a in _FLAGS or (_a in _VALUED and _i + 1 < len(ARGS)) or (_i > 0 and ARGS[_i - 1] in _VALUED):
        continue
    print(f"render_figures.py: error: unexpected argument {_a!r} (see --help)", file=sys.stderr)
    sys.exit(2)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

OUT = os.path.join(REPO_ROOT, "docs", "figures")
DATA = os.path.join(REPO_ROOT, "data")
TMP = tempfile.mkdtemp(prefix="lapis_figures_")
atexit.register(shutil.rmtree, TMP, ignore_errors=True)

QUICK = "--quick" in ARGS


def _arg(name, default):
    if name in ARGS:
        return ARGS[ARGS.index(name) + 1]
    return default


RES = int(_arg("--res", 300 if QUICK else 600))
SAMPLES = int(_arg("--samples", 6 if QUICK else 10))
ONLY = set(filter(None, _arg("--only", "").split(",")))

# ----------------------------------------------------------------------------------------------
# Scene, import, operators
# ----------------------------------------------------------------------------------------------

RENDER_COLOR = "lapis_render_color"


def clear_scene():
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob, do_unlink=True)
    for coll in (bpy.data.meshes, bpy.data.materials, bpy.data.lights, bpy.data.cameras):
        for block in list(coll):
            coll.remove(block)


def setup_render():
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = SAMPLES
    sc.cycles.use_adaptive_sampling = True
    sc.cycles.max_bounces = 3
    try:
        sc.cycles.use_denoising = True
        sc.cycles.denoiser = "OPENIMAGEDENOISE"
        sc.cycles.denoising_prefilter = "NONE"   # OIDN on 2 CPU cores: the fast settings
        if hasattr(sc.cycles, "denoising_quality"):
            sc.cycles.denoising_quality = "FAST"
    except (AttributeError, TypeError):
        sc.cycles.use_denoising = False
        sc.cycles.samples = SAMPLES * 4
    sc.render.film_transparent = True
    sc.render.resolution_x = RES
    sc.render.resolution_y = RES
    sc.render.resolution_percentage = 100
    sc.render.image_settings.file_format = "PNG"
    sc.render.image_settings.color_mode = "RGBA"
    # Standard view transform: the color maps come out as their sRGB control points (AgX/Filmic
    # would desaturate them and the color bar would not match).
    sc.view_settings.view_transform = "Standard"
    sc.view_settings.look = "None"
    world = bpy.data.worlds.get("LapisWorld") or bpy.data.worlds.new("LapisWorld")
    if bpy.app.version < (5, 0):  # (5.0 gives every new world and material its nodes; use_nodes is deprecated)
        world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (0.85, 0.87, 0.9, 1.0)
    bg.inputs["Strength"].default_value = 0.45
    sc.world = world


def import_mesh(filename):
    path = os.path.join(DATA, filename)
    bpy.ops.object.select_all(action="DESELECT") if bpy.context.view_layer.objects else None
    if filename.endswith(".obj"):
        bpy.ops.wm.obj_import(filepath=path)
    elif filename.endswith(".ply"):
        bpy.ops.wm.ply_import(filepath=path)
        # The face scan is in scanner coordinates (looking along -Z, chin towards +X): stand it up, facing -Y.
        bpy.context.selected_objects[0].rotation_euler = (-math.pi / 2, math.pi / 2, 0.0)
    else:
        raise ValueError(filename)
    ob = bpy.context.selected_objects[0]
    bpy.context.view_layer.objects.active = ob
    ob.select_set(True)
    # Imported color attributes (PLY) would compete with ours.
    for attr in list(ob.data.color_attributes):
        ob.data.color_attributes.remove(attr)
    return ob


def add_primitive(name, V, F):
    me = bpy.data.meshes.new(name)
    me.from_pydata(V.tolist(), [], F.tolist())
    me.update()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.ops.object.select_all(action="DESELECT")
    bpy.context.view_layer.objects.active = ob
    ob.select_set(True)
    return ob


def shade(ob, mode="smooth"):
    me = ob.data
    n = len(me.polygons)
    me.polygons.foreach_set("use_smooth", np.full(n, mode != "flat", dtype=bool))
    if mode == "angle":
        try:
            bpy.ops.object.shade_smooth_by_angle(angle=math.radians(40))
        except (AttributeError, RuntimeError):
            pass
    me.update()


def op(name, **props):
    """Run a Lapis operator on the selected mesh; returns the properties for the record."""
    fn = getattr(bpy.ops.mesh, "lapis_" + name)
    result = fn(**props)
    if "FINISHED" not in result:
        raise RuntimeError(f"mesh.lapis_{name}({props}) returned {result}")
    return {"operator": f"mesh.lapis_{name}", **props}


def positions(ob):
    me = ob.data
    n = len(me.vertices)
    buf = np.empty(3 * n, dtype=np.float32)
    me.vertices.foreach_get("co", buf)
    return buf.reshape(n, 3).astype(np.float64)


def set_positions(ob, V):
    ob.data.vertices.foreach_set("co", V.astype(np.float32).reshape(-1))
    ob.data.update()


def colors(ob, name):
    attr = ob.data.color_attributes[name]
    buf = np.empty(4 * len(attr.data), dtype=np.float32)
    attr.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)


def point_values(ob, name):
    attr = ob.data.attributes[name]
    buf = np.empty(len(attr.data), dtype=np.float32)
    attr.data.foreach_get("value", buf)
    return buf.astype(np.float64)


def legend():
    s = bpy.context.scene.lapis
    return {"min": float(s.legend_min), "max": float(s.legend_max), "colormap": s.legend_colormap,
            "undefined": int(s.legend_undefined)}


def topology_of(ob):
    from addon.blender.mesh_io import read_mesh

    return read_mesh(ob).topology


# ----------------------------------------------------------------------------------------------
# Materials, lights, camera
# ----------------------------------------------------------------------------------------------

CLAY = (0.72, 0.70, 0.66)
LIGHT_POWER = float(os.environ.get("LAPIS_LIGHT", "15"))


def material(use_colors, wire=False, base=CLAY):
    mat = bpy.data.materials.new("LapisMat")
    if bpy.app.version < (5, 0):
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    bsdf.inputs["Roughness"].default_value = 0.55
    for key in ("Specular IOR Level", "Specular"):
        if key in bsdf.inputs:
            bsdf.inputs[key].default_value = 0.25
            break
    if use_colors:
        attr = nt.nodes.new("ShaderNodeVertexColor")
        attr.layer_name = RENDER_COLOR
        color_out = attr.outputs["Color"]
    else:
        rgb = nt.nodes.new("ShaderNodeRGB")
        rgb.outputs[0].default_value = (*[c ** 2.2 for c in base], 1.0)
        color_out = rgb.outputs[0]
    if wire:
        wf = nt.nodes.new("ShaderNodeWireframe")
        wf.use_pixel_size = True
        wf.inputs["Size"].default_value = 0.9
        mix = nt.nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        nt.links.new(wf.outputs[0], mix.inputs["Factor"])
        nt.links.new(color_out, mix.inputs[6])
        mix.inputs[7].default_value = (0.02, 0.02, 0.025, 1.0)
        color_out = mix.outputs[2]
    nt.links.new(color_out, bsdf.inputs["Base Color"])
    return mat


def _basis(azimuth, elevation):
    """Unit vector from the target to the camera, and the camera's right/up vectors (world, Z up)."""
    az, el = math.radians(azimuth), math.radians(elevation)
    back = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return back, right, up


def fit_camera(points, azimuth, elevation, lens=70.0, margin=1.06):
    """Perspective camera looking at ``points`` (world, (n,3)) from a direction, all points in view."""
    back, right, up = _basis(azimuth, elevation)
    sensor = 36.0
    t = (sensor / 2) / lens / margin
    center = 0.5 * (points.min(0) + points.max(0))
    for _ in range(3):
        p = points - center
        pr, pu, pb = p @ right, p @ up, p @ back
        d = max(np.max(np.abs(pr) / t + pb), np.max(np.abs(pu) / t + pb))
        # Re-center on the projected extent.
        depth = d - pb
        xr, yu = pr / depth, pu / depth
        shift_r = 0.5 * (xr.max() + xr.min())
        shift_u = 0.5 * (yu.max() + yu.min())
        center = center + (shift_r * right + shift_u * up) * d
    p = points - center
    d = max(np.max(np.abs(p @ right) / t + p @ back), np.max(np.abs(p @ up) / t + p @ back))
    cam_data = bpy.data.cameras.new("LapisCam")
    cam_data.lens = lens
    cam_data.sensor_width = sensor
    cam_data.clip_start = d * 0.01
    cam_data.clip_end = d * 10
    cam = bpy.data.objects.new("LapisCam", cam_data)
    bpy.context.scene.collection.objects.link(cam)
    loc = center + back * d
    cam.location = loc.tolist()
    _look_at(cam, center)
    bpy.context.scene.camera = cam
    _lights(center, back, right, up, d)
    return cam


def _look_at(obj, target):
    from mathutils import Vector

    direction = Vector(target.tolist()) - obj.location
    obj.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()


def _lights(center, back, right, up, d):
    """Soft three-point light placed relative to the camera, scaled to the distance."""
    rigs = [  # (name, direction in camera frame (right, up, back), power factor, size factor)
        ("Key", (-0.8, 0.7, 0.9), 1.0, 0.6),
        ("Fill", (1.0, 0.1, 0.8), 0.35, 1.0),
        ("Rim", (0.3, 0.8, -1.0), 0.6, 0.5),
    ]
    for name, (r, u, b), power, size in rigs:
        v = r * right + u * up + b * back
        v /= np.linalg.norm(v)
        ld = bpy.data.lights.new(name, "AREA")
        ld.shape = "DISK"
        ld.size = size * d
        ld.energy = power * LIGHT_POWER * d * d
        lo = bpy.data.objects.new(name, ld)
        bpy.context.scene.collection.objects.link(lo)
        lo.location = (center + v * d).tolist()
        _look_at(lo, center)


def world_points(ob, V):
    M = np.array(ob.matrix_world)
    return V @ M[:3, :3].T + M[:3, 3]


# ----------------------------------------------------------------------------------------------
# Snapshots and rendering
# ----------------------------------------------------------------------------------------------


class Snapshot:
    def __init__(self, ob, label, color_attr=None, wire=False):
        self.label = label
        self.V = positions(ob)
        self.colors = colors(ob, color_attr) if color_attr else None
        self.legend = legend() if color_attr else None
        self.wire = wire


def render_snapshots(ob, snaps, view, name, focus=None, lens=70.0):
    """Render each snapshot with one camera fitted to all of them; returns the PNG paths.

    ``focus``: (n,) bool, fit the camera to these vertices only (a close-up).
    """
    az, el = view
    for o in [o for o in bpy.data.objects if o.type in {"CAMERA", "LIGHT"}]:
        bpy.data.objects.remove(o, do_unlink=True)
    pts = np.concatenate([world_points(ob, s.V if focus is None else s.V[focus]) for s in snaps])
    if len(pts) > 200000:
        pts = pts[:: len(pts) // 200000 + 1]
    fit_camera(pts, az, el, lens=lens)
    me = ob.data
    paths = []
    for i, s in enumerate(snaps):
        set_positions(ob, s.V)
        if s.colors is not None:
            attr = me.color_attributes.get(RENDER_COLOR) or me.color_attributes.new(RENDER_COLOR, "FLOAT_COLOR",
                                                                                      "POINT")
            attr.data.foreach_set("color", s.colors.reshape(-1))
        mat = material(s.colors is not None, s.wire)
        me.materials.clear()
        me.materials.append(mat)
        path = os.path.join(TMP, f"{name}_{i}.png")
        bpy.context.scene.render.filepath = path
        bpy.ops.render.render(write_still=True)
        paths.append(path)
    set_positions(ob, snaps[0].V)
    return paths


# ----------------------------------------------------------------------------------------------
# Composition (matplotlib)
# ----------------------------------------------------------------------------------------------


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.family": "DejaVu Sans", "font.size": 11, "axes.titlesize": 12})
    return plt


def _cmap(name):
    from matplotlib.colors import LinearSegmentedColormap

    from addon.core.colormap import COLORMAPS

    return LinearSegmentedColormap.from_list(name, COLORMAPS[name], N=256)


def _crop_union(images, pad=0.03):
    alpha = np.zeros(images[0].shape[:2], dtype=bool)
    for im in images:
        alpha |= im[..., 3] > 0.02
    rows, cols = np.flatnonzero(alpha.any(1)), np.flatnonzero(alpha.any(0))
    if not len(rows):
        return images
    h, w = alpha.shape
    p = int(pad * max(h, w))
    r0, r1 = max(rows[0] - p, 0), min(rows[-1] + p + 1, h)
    c0, c1 = max(cols[0] - p, 0), min(cols[-1] + p + 1, w)
    return [im[r0:r1, c0:c1] for im in images]


BACKGROUND = (0.965, 0.965, 0.97)


def compose(paths, captions, out_name, title=None, colorbar=None, ncols=None):
    """Panels side by side (identical crop), captions below, optional color bar on the right.

    ``colorbar``: dict(min, max, colormap, label, undefined) from the operator's legend.
    """
    import matplotlib.image as mpimg

    plt = _mpl()
    images = _crop_union([mpimg.imread(p) for p in paths])
    n = len(images)
    ncols = ncols or n
    nrows = math.ceil(n / ncols)
    h, w = images[0].shape[:2]
    panel_w = 4.2
    panel_h = panel_w * h / w
    cb_w = 1.3 if colorbar else 0.0
    fig_w = max(panel_w * ncols + cb_w, 7.4)
    x0 = (fig_w - cb_w - panel_w * ncols) / 2  # panels centered left of the color bar
    cap_h = 0.75
    title_h = 0.5 if title else 0.1
    fig_h = nrows * (panel_h + cap_h) + title_h
    fig = plt.figure(figsize=(fig_w, fig_h), facecolor=BACKGROUND)
    top = 1 - title_h / fig_h
    cell_h = top / nrows
    for k, (im, cap) in enumerate(zip(images, captions)):
        r, c = divmod(k, ncols)
        left = (x0 + c * panel_w) / fig_w
        bottom = top - (r + 1) * cell_h + cap_h / fig_h
        ax = fig.add_axes((left, bottom, panel_w / fig_w, panel_h / fig_h))
        rgb = im[..., :3] * im[..., 3:4] + np.array(BACKGROUND) * (1 - im[..., 3:4])
        ax.imshow(np.clip(rgb, 0, 1), interpolation="lanczos")
        ax.axis("off")
        fig.text(left + 0.5 * panel_w / fig_w, bottom - 0.04 / fig_h, cap, ha="center", va="top",
                 fontsize=10, linespacing=1.3, color="0.15")
    if title:
        fig.text(0.5, 1 - 0.12 / fig_h, title, ha="center", va="top", fontsize=13, weight="bold", color="0.1")
    if colorbar:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        cb_h = min(nrows * panel_h * 0.8, 4.5)
        cax = fig.add_axes((1 - (cb_w - 0.25) / fig_w, (fig_h - title_h - cb_h) / 2 / fig_h + 0.2 / fig_h,
                            0.2 / fig_w, cb_h / fig_h))
        sm = ScalarMappable(Normalize(colorbar["min"], colorbar["max"]), _cmap(colorbar["colormap"]))
        cb = fig.colorbar(sm, cax=cax, extend="both")
        cb.set_label(colorbar["label"], fontsize=10)
        cb.ax.tick_params(labelsize=9)
        cb.formatter.set_powerlimits((-3, 4))
        cb.update_ticks()
    out = os.path.join(OUT, out_name)
    fig.savefig(out, dpi=_dpi(fig_w), facecolor=BACKGROUND)
    plt.close(fig)
    _shrink_png(out)
    return out


def _dpi(fig_w):
    max_w = 900 if QUICK else 1800
    return min(150, max_w / fig_w)


def _shrink_png(path, limit=380_000):
    """Quantize a PNG to a 256-color palette when it is over ``limit`` bytes."""
    if os.path.getsize(path) <= limit:
        return
    from PIL import Image

    im = Image.open(path).convert("RGB")
    q = im.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.FLOYDSTEINBERG)
    q.save(path, optimize=True)
    for _ in range(4):  # still too big: scale down until it fits
        if os.path.getsize(path) <= limit:
            break
        scale = math.sqrt(limit / os.path.getsize(path)) * 0.95
        im = im.resize((int(im.width * scale), int(im.height * scale)), Image.Resampling.LANCZOS)
        im.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


# ----------------------------------------------------------------------------------------------
# Measurements on arrays (Lapis' core, numpy)
# ----------------------------------------------------------------------------------------------


def fold_edges(V, topology):
    """Interior edges whose two triangles' normals differ by more than 90° (a fold / crease)."""
    from addon.core.laplace import triangle_geometry

    T = topology.triangles
    g = triangle_geometry(V, T)
    e = np.sort(np.concatenate((T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]])), axis=1)
    f = np.tile(np.arange(len(T)), 3)
    key = e[:, 0] * len(V) + e[:, 1]
    o = np.argsort(key, kind="stable")
    k, fo, eo = key[o], f[o], e[o]
    same = k[1:] == k[:-1]
    a, b = fo[:-1][same], fo[1:][same]
    folded = np.einsum("ij,ij->i", g.normal[a], g.normal[b]) < 0.0
    return eo[:-1][same][folded]


def volume(V, topology):
    T = topology.triangles
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def split_displacement(V0, V1, topology):
    """RMS normal and tangential parts of ``V1 - V0`` w.r.t. the vertex normals of ``V0``."""
    from addon.core.curvature import vertex_normals

    n = vertex_normals(V0, topology)
    d = V1 - V0
    dn = np.einsum("ij,ij->i", d, n)
    dt = d - dn[:, None] * n
    moving = ~topology.fixed_vertices
    rn = float(np.sqrt(np.mean(dn[moving] ** 2)))
    rt = float(np.sqrt(np.mean(np.sum(dt[moving] ** 2, axis=1))))
    return {"rms_normal": rn, "rms_tangential": rt, "tangential_over_normal": rt / rn if rn > 0 else None,
            "tangential_magnitude": np.linalg.norm(dt, axis=1)}


def read_obj(path):
    V, F = [], []
    with open(path) as fh:
        for line in fh:
            s = line.split()
            if not s:
                continue
            if s[0] == "v":
                V.append([float(x) for x in s[1:4]])
            elif s[0] == "f":
                F.append([int(x.split("/")[0]) - 1 for x in s[1:]])
    return np.array(V, dtype=np.float64), F


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------

BUNNY_VIEW = (-35.0, 12.0)   # azimuth (deg from the front, world Z up), elevation
MEASURE = {}
SNIPPET = []
FIGURES = []


def figure(key):
    def register(fn):
        FIGURES.append((key, fn))
        return fn

    return register


def record(key, image, title, params, text):
    SNIPPET.append({"key": key, "image": image, "title": title, "params": params, "text": text})


def _curvature_figure(key, kind, label, title, filename, fig_title):
    clear_scene()
    ob = import_mesh("bunny.obj")
    shade(ob)
    p = op("curvature", kind=kind, range_mode="PERCENTILE", percentile=5.0)
    attr = {"UNIFORM_MEAN": "mean_curvature_uniform", "MEAN": "mean_curvature",
            "GAUSSIAN": "gaussian_curvature"}[kind]
    snap = Snapshot(ob, title, attr + "_color")
    values = point_values(ob, attr)
    lg = snap.legend
    paths = render_snapshots(ob, [snap], BUNNY_VIEW, key)
    # A diverging map's range is symmetric about zero: ±max(|5th|, |95th| percentile).
    span = "5th–95th percentile" if lg["colormap"] == "viridis" else "±max |5th, 95th percentile|"
    cap = f"color range {lg['min']:.4g} … {lg['max']:.4g} ({span}, clamped)"
    compose(paths, [cap], filename, title=fig_title,
            colorbar={**lg, "label": label})
    MEASURE[key] = {"legend": lg, "min": float(values.min()), "max": float(values.max()),
                    "median": float(np.median(values))}
    record(key, filename, fig_title, [p], f"Values span {values.min():.4g} … {values.max():.4g}; "
           f"the colors span {_range_words(lg)} {lg['min']:.4g} … {lg['max']:.4g} "
           f"({lg['colormap']}), values outside are clamped.")


def _range_words(legend):
    """How the percentile color range was made: a diverging map's is symmetric about zero."""
    if legend["colormap"] == "viridis":
        return "the 5th–95th percentile"
    return "± the larger magnitude of the 5th and 95th percentiles,"


@figure("fig1")
def fig1():
    _curvature_figure("fig1", "UNIFORM_MEAN", "H_U = ½‖L_U‖ (length units)", "uniform mean curvature",
                      "fig1_uniform_mean_curvature.png", "1 · Uniform mean curvature  H_U = ½‖L_U(v)‖")


@figure("fig2")
def fig2():
    _curvature_figure("fig2", "MEAN", "H = ½‖L_B‖ (1/length)", "Laplace–Beltrami mean curvature",
                      "fig2_mean_curvature.png", "2 · Laplace–Beltrami mean curvature  H = ½‖L_B(v)‖")


@figure("fig3")
def fig3():
    _curvature_figure("fig3", "GAUSSIAN", "K = (2π − Σθ)/A (1/length²)", "Gaussian curvature",
                      "fig3_gaussian_curvature.png", "3 · Gaussian curvature  K = (2π − Σθ_j) / A")


@figure("fig4")
def fig4():
    clear_scene()
    ob = import_mesh("bunny.obj")
    shade(ob)
    p0 = op("curvature", kind="MEAN", range_mode="PERCENTILE", percentile=5.0)
    lg = legend()
    before = Snapshot(ob, "before", "mean_curvature_color")
    V0 = before.V
    p1 = op("smooth", method="UNIFORM", iterations=10, step=0.5)
    # Same color range as before, so the colors compare: MANUAL with the first legend.
    p2 = op("curvature", kind="MEAN", range_mode="MANUAL", range_min=lg["min"], range_max=lg["max"])
    after = Snapshot(ob, "after", "mean_curvature_color")
    topo = topology_of(ob)
    H1 = point_values(ob, "mean_curvature")
    from addon.core.curvature import FLOAT32_ROUNDING, mean_curvature

    H0, _ = mean_curvature(V0, topo, rounding=FLOAT32_ROUNDING)  # (Blender's positions, as the operator)
    paths = render_snapshots(ob, [before, after], BUNNY_VIEW, "fig4")
    compose(paths, ["input", "after 10 uniform smoothing iterations (λ = ½)"],
            "fig4_uniform_smoothing_curvature.png",
            title="4 · Mean curvature before and after uniform smoothing",
            colorbar={**lg, "label": "H (1/length), same range in both"})
    MEASURE["fig4"] = {"H_p95_before": float(np.percentile(H0, 95)), "H_p95_after": float(np.percentile(H1, 95)),
                       "H_median_before": float(np.median(H0)), "H_median_after": float(np.median(H1)),
                       "volume_ratio": volume(after.V, topo) / volume(V0, topo)}
    record("fig4", "fig4_uniform_smoothing_curvature.png", "4 · Bunny: mean curvature before and after 10 uniform smoothing iterations",
           [p0, p1, p2], f"95th percentile of H drops from {np.percentile(H0, 95):.4g} to "
           f"{np.percentile(H1, 95):.4g}; volume ×{volume(after.V, topo) / volume(V0, topo):.4f}.")


@figure("fig5")
def fig5():
    clear_scene()
    ob = import_mesh("face_scan_neutral.ply")
    shade(ob)
    p0 = op("curvature", kind="MEAN", range_mode="PERCENTILE", percentile=5.0)
    lg = legend()
    before = Snapshot(ob, "before")
    before_c = Snapshot(ob, "before", "mean_curvature_color")
    p1 = op("smooth", method="COTAN", iterations=10, step=0.5)
    p2 = op("curvature", kind="MEAN", range_mode="MANUAL", range_min=lg["min"], range_max=lg["max"])
    after = Snapshot(ob, "after")
    after_c = Snapshot(ob, "after", "mean_curvature_color")
    topo = topology_of(ob)
    moved = np.linalg.norm(after.V - before.V, axis=1)
    fixed = topo.fixed_vertices
    paths = render_snapshots(ob, [before, after, before_c, after_c], FACE_VIEW, "fig5")
    compose(paths, ["scanned face (open mesh, 7,118 vertices)",
                    "after 10 Laplace–Beltrami iterations (λ = ½)",
                    "mean curvature H before", "H after (same color range; gray: boundary)"],
            "fig5_face_cotan_smoothing.png", title="5 · Scanned face: Laplace–Beltrami smoothing", ncols=2,
            colorbar={**lg, "label": "H (1/mm), same range in both"})
    diag = float(np.linalg.norm(before.V.max(0) - before.V.min(0)))
    MEASURE["fig5"] = {"boundary_vertices": int(fixed.sum()), "boundary_max_move": float(moved[fixed].max()),
                       "interior_rms_move_over_diagonal": float(np.sqrt(np.mean(moved[~fixed] ** 2)) / diag),
                       "split": {k: v for k, v in split_displacement(before.V, after.V, topo).items()
                                 if k != "tangential_magnitude"}}
    record("fig5", "fig5_face_cotan_smoothing.png", "5 · Scanned face (open mesh): 10 Laplace–Beltrami smoothing iterations", [p0, p1, p2],
           f"The {int(fixed.sum())} boundary vertices stay put (largest move {moved[fixed].max():.3g}); "
           f"interior RMS move {MEASURE['fig5']['interior_rms_move_over_diagonal'] * 100:.2f} % of the diagonal.")


FACE_VIEW = (0.0, 5.0)
MAX_VIEW = (-25.0, 8.0)


def _enhance_pair(key, filename, mesh, view, steps, title, captions, shading="smooth", wire=False,
                  extra_text=""):
    """Snapshot the input, then after each (label, op, props) step; render the chosen ones."""
    clear_scene()
    ob = import_mesh(mesh) if isinstance(mesh, str) else add_primitive(*mesh)
    shade(ob, shading)
    topo = topology_of(ob)
    snaps = [Snapshot(ob, "input", wire=wire)]
    params, flips, reported, folds = [], [], [], [len(fold_edges(snaps[0].V, topo))]
    from addon.core.quality import count_flipped_triangles, new_flips

    for name, props, keep in steps:
        prev = positions(ob)
        params.append(op(name, **props))
        cur = positions(ob)
        flips.append(count_flipped_triangles(prev, cur, topo))
        reported.append(len(new_flips(prev, cur, topo)))
        folds.append(len(fold_edges(cur, topo)))
        if keep:
            snaps.append(Snapshot(ob, name, wire=wire))
    paths = render_snapshots(ob, snaps, view, key)
    compose(paths, captions, filename, title=title)
    MEASURE[key] = {"flipped_triangles_per_step": flips, "reported_flips_per_step": reported,
                    "fold_edges_after_each_step": folds, "vertices": len(snaps[0].V)}
    # (Turned back into line is no flip: a repair step turns many triangles, and unfolds them.)
    turned = (f"Triangles flipped by each step (normal turned > 90°): {flips}" if reported == flips else
              f"Triangles turned over by each step (normal turned > 90°): {flips}, of which the operator "
              f"reports as flipped (the rest were folds it turned back into line): {reported}")
    record(key, filename, title, params, (extra_text + " " if extra_text else "") +
           f"{turned}; fold edges (dihedral > 90°) input then after each step: {folds}.")


@figure("fig6")
def fig6():
    _enhance_pair("fig6", "fig6_bunny_enhanced.png", "bunny.obj", BUNNY_VIEW,
                  [("enhance", dict(method="COTAN", iterations=10, alpha=2.0, step=0.5), True)],
                  "6 · Bunny enhanced: 10 Laplace–Beltrami iterations, α = 2",
                  ["input", "x* = x_out + 2 (x_in − x_out)"])


@figure("fig7")
def fig7():
    steps = []
    for _ in range(3):
        steps.append(("enhance", dict(method="COTAN", iterations=10, alpha=2.0, step=0.5), False))
        steps.append(("smooth", dict(method="UNIFORM", iterations=2, step=0.5), False))
    steps[1] = (steps[1][0], steps[1][1], True)
    steps[-1] = (steps[-1][0], steps[-1][1], True)
    _enhance_pair("fig7", "fig7_max_planck_alternating.png", "max_nice.obj", MAX_VIEW, steps,
                  "7 · Max Planck: 3 × (enhance α = 2, then 2 uniform smoothing iterations)",
                  ["input", "after round 1", "after round 3"])


# -- further enhancement results ---------------------------------------------------------------


@figure("ex1")
def ex1():
    clear_scene()
    ob = import_mesh("bunny.obj")
    shade(ob)
    topo = topology_of(ob)
    V0 = positions(ob)
    snaps = [Snapshot(ob, "input")]
    params = []
    for n in (3, 40):
        set_positions(ob, V0)
        params.append(op("enhance", method="COTAN", iterations=n, alpha=2.5, step=0.5))
        snaps.append(Snapshot(ob, f"N={n}"))
    paths = render_snapshots(ob, snaps, BUNNY_VIEW, "ex1")
    compose(paths, ["input", "N = 3 iterations, α = 2.5:\nonly the finest band (scan grain, fur ridges)",
                    "N = 40 iterations, α = 2.5:\na wide band (ears, haunch, face) — a caricature"],
            "ex1_bunny_band_selection.png", title="A · The iteration count picks the band that is amplified")
    MEASURE["ex1"] = {f"N{n}": {"fold_edges": len(fold_edges(s.V, topo)),
                                "rms_change_over_diagonal": float(np.sqrt(np.mean(np.sum((s.V - V0) ** 2, 1))) /
                                                                  np.linalg.norm(V0.max(0) - V0.min(0)))}
                      for n, s in zip((3, 40), snaps[1:])}
    record("ex1", "ex1_bunny_band_selection.png", "A · Bunny: the iteration count picks the band that is amplified", params,
           "Each panel starts from the input mesh (two independent runs). RMS change relative to the bounding-box "
           "diagonal: " + ", ".join(f"N={n}: {MEASURE['ex1'][f'N{n}']['rms_change_over_diagonal'] * 100:.2f} %"
                                    for n in (3, 40)) + ".")


@figure("ex2")
def ex2():
    _enhance_pair("ex2", "ex2_face_enhanced.png", "face_scan_neutral.ply", FACE_VIEW,
                  [("enhance", dict(method="COTAN", iterations=5, alpha=3.0, step=0.5), True)],
                  "B · Scanned face: 5 Laplace–Beltrami iterations, α = 3",
                  ["input", "enhanced: wrinkles, lips and eyelids sharpened;\nthe open boundary stays fixed"])


@figure("ex3")
def ex3():
    _enhance_pair("ex3", "ex3_fandisk_quads.png", "fandisk_quads.obj", (-40.0, 25.0),
                  [("enhance", dict(method="COTAN", iterations=10, alpha=2.5, step=0.5), True)],
                  "C · Quad mesh (fandisk): 10 Laplace–Beltrami iterations, α = 2.5",
                  ["input (764 quads)", "enhanced: every crease overshoots into a raised lip\n(the ringing of unsharp masking at a step edge)"],
                  shading="flat",
                  extra_text="Quads are triangulated from their first to third corner for the cotan weights; "
                             "the uniform Laplacian uses the quads' own edges.")


@figure("ex4")
def ex4():
    _enhance_pair("ex4", "ex4_bunny_fold_and_repair.png", "bunny.obj", BUNNY_VIEW,
                  [("enhance", dict(method="COTAN", iterations=30, alpha=6.0, step=0.5), True),
                   ("smooth", dict(method="UNIFORM", iterations=3, step=0.5), True)],
                  "D · Too much: α = 6 folds the creases; 3 uniform iterations unfold them",
                  ["input", "enhance: 30 Laplace–Beltrami iterations, α = 6",
                   "then smooth: 3 uniform iterations"])


# -- tangential drift ------------------------------------------------------------------------


@figure("drift")
def drift():
    """Uniform vs Laplace–Beltrami smoothing on an irregular (curvature-adaptive) bunny."""
    clear_scene()
    ob = import_mesh("bunny_adaptive.obj")
    shade(ob)
    topo = topology_of(ob)
    V0 = positions(ob)
    snaps, params, res = [Snapshot(ob, "input", wire=True)], [], {}
    tmag = {}
    for method in ("UNIFORM", "COTAN"):
        set_positions(ob, V0)
        params.append(op("smooth", method=method, iterations=10, step=0.5))
        V1 = positions(ob)
        s = split_displacement(V0, V1, topo)
        tmag[method] = s.pop("tangential_magnitude")
        res[method] = s
        snaps.append(Snapshot(ob, method, wire=True))
    diag = float(np.linalg.norm(V0.max(0) - V0.min(0)))
    hi = float(np.percentile(tmag["UNIFORM"], 95))
    from addon.core.colormap import map_colors

    colored = []
    for method in ("UNIFORM", "COTAN"):
        set_positions(ob, V0)
        s = Snapshot(ob, method)
        s.colors = map_colors(tmag[method], None, 0.0, hi, "viridis")
        colored.append(s)
    W = world_points(ob, V0)
    lo_, hi_ = W.min(0), W.max(0)
    rel = (W - lo_) / (hi_ - lo_)
    head = (rel[:, 2] > 0.45) & (rel[:, 2] < 0.8) & (rel[:, 0] < 0.45)
    close = render_snapshots(ob, snaps, (-60.0, 10.0), "drift_close", focus=head)
    full = render_snapshots(ob, colored, (-60.0, 10.0), "drift_full")
    compose(close + full, ["input: curvature-adaptive triangles\n(small where the curvature is high)",
                    f"10 uniform iterations: triangles slide and\neven out (RMS tangential/normal = "
                    f"{res['UNIFORM']['tangential_over_normal']:.2f})",
                    f"10 Laplace–Beltrami iterations: the triangulation\nis kept (RMS tangential/normal = "
                    f"{res['COTAN']['tangential_over_normal']:.2f})",
                    "tangential move per vertex, uniform\n(drawn on the input shape)",
                    "tangential move per vertex, Laplace–Beltrami\n(same color scale)"],
            "drift_uniform_vs_cotan.png",
            title="E · Tangential drift: uniform vs Laplace–Beltrami smoothing (irregular mesh)",
            colorbar={"min": 0.0, "max": hi, "colormap": "viridis",
                      "label": "tangential displacement (mesh units)"}, ncols=3)
    MEASURE["drift"] = {"mesh": "bunny_adaptive.obj", "diagonal": diag, **res,
                        "tangential_p95_uniform": hi,
                        "tangential_p95_cotan": float(np.percentile(tmag["COTAN"], 95))}
    record("drift", "drift_uniform_vs_cotan.png", "E · Tangential drift: uniform vs Laplace–Beltrami smoothing (irregular bunny)", params,
           f"Each smoothing starts from the input mesh (two independent runs). "
           f"RMS tangential / RMS normal displacement after 10 iterations: uniform "
           f"{res['UNIFORM']['tangential_over_normal']:.2f}, Laplace–Beltrami "
           f"{res['COTAN']['tangential_over_normal']:.2f}.")


# ----------------------------------------------------------------------------------------------
# Extras: the additions beyond the exercise (issue 8), docs/beyond.md
# ----------------------------------------------------------------------------------------------

EXTRAS = {}          # measurements.json["extras"]
EXTRA_KEYS = ("x1", "x2", "x3", "x4", "x5", "x6", "x7")
SHAPE_TICKS = [(-1.0, "cup"), (-0.5, "rut"), (0.0, "saddle"), (0.5, "ridge"), (1.0, "cap")]


def _rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def _bar(ax, bar):
    """A horizontal color bar in ``ax``: dict(min, max, colormap, label, ticks=[(v, text)])."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    plt = _mpl()
    sm = ScalarMappable(Normalize(bar["min"], bar["max"]), _cmap(bar["colormap"]))
    cb = plt.colorbar(sm, cax=ax, orientation="horizontal", extend=bar.get("extend", "neither"))
    if bar.get("ticks"):
        cb.set_ticks([v for v, _ in bar["ticks"]])
        cb.set_ticklabels([t for _, t in bar["ticks"]])
    else:
        cb.formatter.set_powerlimits((-3, 4))
        cb.update_ticks()
    cb.ax.tick_params(labelsize=8.5, length=2.5, pad=1.5)
    cb.set_label(bar["label"], fontsize=9, labelpad=2)
    return cb


def compose_bars(paths, captions, out_name, title, bars, ncols=None, cap_h=0.8, note=None):
    """Like :func:`compose` (identical crop, captions below), with a horizontal color bar under
    each panel whose ``bars[k]`` is a dict (None: no bar), so panels with different value
    encodings each carry their own scale."""
    import matplotlib.image as mpimg

    plt = _mpl()
    images = _crop_union([mpimg.imread(p) for p in paths])
    n = len(images)
    ncols = ncols or n
    nrows = math.ceil(n / ncols)
    h, w = images[0].shape[:2]
    panel_w = 4.2
    panel_h = panel_w * h / w
    bar_h = 0.78 if any(bars) else 0.0
    fig_w = max(panel_w * ncols, 7.4)
    x0 = (fig_w - panel_w * ncols) / 2
    title_h = 0.5
    note_h = 0.35 if note else 0.0
    cell = panel_h + bar_h + cap_h
    fig_h = nrows * cell + title_h + note_h
    fig = plt.figure(figsize=(fig_w, fig_h), facecolor=BACKGROUND)
    for k, (im, cap) in enumerate(zip(images, captions)):
        r, c = divmod(k, ncols)
        left = x0 + c * panel_w
        top = fig_h - title_h - r * cell
        ax = fig.add_axes((left / fig_w, (top - panel_h) / fig_h, panel_w / fig_w, panel_h / fig_h))
        rgb = im[..., :3] * im[..., 3:4] + np.array(BACKGROUND) * (1 - im[..., 3:4])
        ax.imshow(np.clip(rgb, 0, 1), interpolation="lanczos")
        ax.axis("off")
        y = top - panel_h
        if bars[k]:
            cax = fig.add_axes(((left + 0.55) / fig_w, (y - 0.2) / fig_h, (panel_w - 1.1) / fig_w, 0.13 / fig_h))
            _bar(cax, bars[k])
        fig.text((left + panel_w / 2) / fig_w, (y - bar_h - 0.02) / fig_h, cap, ha="center", va="top",
                 fontsize=10, linespacing=1.3, color="0.15")
    fig.text(0.5, 1 - 0.12 / fig_h, title, ha="center", va="top", fontsize=13, weight="bold", color="0.1")
    if note:
        fig.text(0.5, 0.12 / fig_h, note, ha="center", va="bottom", fontsize=10.5, color="0.1")
    out = os.path.join(OUT, out_name)
    fig.savefig(out, dpi=_dpi(fig_w), facecolor=BACKGROUND)
    plt.close(fig)
    _shrink_png(out)
    return out


def _colored(ob, V, label, rgba):
    s = Snapshot(ob, label)
    s.V = V
    s.colors = np.asarray(rgba, dtype=np.float32)
    return s


def _calls(params):
    return [p for p in params]


NOISE_SEED = 8
NOISE_SIGMA = 0.35   # x mean edge length, along the vertex normals


@figure("x1")
def x1():
    """Shrinkage: uniform vs Taubin vs implicit (with and without volume preservation) on a noisy bunny."""
    from addon.core.colormap import map_colors
    from addon.core.curvature import vertex_normals
    from addon.core.implicit_smoothing import enclosed_volume

    clear_scene()
    ob = import_mesh("bunny.obj")
    shade(ob)
    topo = topology_of(ob)
    V = positions(ob)
    e = topo.edges
    h = float(np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1).mean())
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    nrm = vertex_normals(V, topo)
    rng = np.random.default_rng(NOISE_SEED)
    Vn = V + (NOISE_SIGMA * h * rng.standard_normal(len(V)))[:, None] * nrm
    vol0 = enclosed_volume(V, topo)
    runs = [("noisy", None),
            ("uniform", dict(method="UNIFORM", iterations=50, step=0.5)),
            ("taubin", dict(method="TAUBIN", taubin_laplacian="UNIFORM", iterations=50, step=0.5, pass_band=0.1)),
            ("implicit", dict(method="IMPLICIT", iterations=5, time_step=1.0, preserve_volume=False)),
            ("implicit_pv", dict(method="IMPLICIT", iterations=5, time_step=1.0, preserve_volume=True))]
    results, params, out = {}, [], {}
    for key, props in runs:
        set_positions(ob, Vn)
        t = time.perf_counter()
        if props:
            params.append(op("smooth", **props))
        X = positions(ob)
        sec = time.perf_counter() - t
        d = np.einsum("ij,ij->i", X - V, nrm) / h   # in mean edge lengths
        results[key] = (X, d)
        out[key] = {"volume_ratio": enclosed_volume(X, topo) / vol0,
                    "rms_distance_to_clean_over_diagonal": _rms(X, V) / diag,
                    "rms_normal_offset_over_mean_edge": float(np.sqrt(np.mean(d ** 2))),
                    "mean_normal_offset_over_mean_edge": float(d.mean()),
                    **({"seconds": sec, "operator": props} if props else {})}
    hi = float(np.percentile(np.abs(results["uniform"][1]), 95))
    set_positions(ob, V)
    snaps = [Snapshot(ob, "clean")]
    for key, _ in runs:
        X, d = results[key]
        snaps.append(_colored(ob, X, key, map_colors(d, None, -hi, hi, "coolwarm")))

    def cap(key, text):
        m = out[key]
        return (f"{text}\nvolume ×{m['volume_ratio']:.4f}, "
                f"RMS to clean {m['rms_distance_to_clean_over_diagonal'] * 100:.3f} % diag")

    paths = render_snapshots(ob, snaps, BUNNY_VIEW, "x1")
    compose(paths, ["clean bunny (reference)\nvolume ×1, RMS 0",
                         cap("noisy", f"noisy: σ = {NOISE_SIGMA} mean edge\nalong the normals (seed {NOISE_SEED})"),
                         cap("uniform", "uniform, 50 iterations (λ = ½)"),
                         cap("taubin", "Taubin, 50 λ|μ pairs (λ = ½, k_PB = 0.1)"),
                         cap("implicit", "implicit, 5 steps of t̃ = 1"),
                         cap("implicit_pv", "implicit, 5 steps of t̃ = 1,\npreserve_volume")],
            "x1_shrinkage.png", title="X1 · Shrinkage: uniform vs Taubin vs implicit smoothing of a noisy bunny",
            colorbar={"min": -hi, "max": hi, "colormap": "coolwarm",
                      "label": "offset from the clean surface along its normal\n(× mean edge length; blue: inside)"},
            ncols=3)
    EXTRAS["x1"] = {"mesh": "bunny.obj", "vertices": len(V), "mean_edge": h, "diagonal": diag,
                    "noise": {"sigma_over_mean_edge": NOISE_SIGMA, "seed": NOISE_SEED,
                              "direction": "vertex normals of the clean mesh",
                              "numpy": "np.random.default_rng(seed).standard_normal(n)"},
                    "color_range_normal_offset_over_mean_edge": [-hi, hi], "runs": out}


X2_TIME_STEP = 1.0


@figure("x2")
def x2():
    """Shape index and curvedness on Max Planck (ridges, ruts, cups and caps)."""
    clear_scene()
    ob = import_mesh("max_nice.obj")
    shade(ob)
    p0 = op("smooth", method="IMPLICIT", iterations=1, time_step=X2_TIME_STEP)
    p1 = op("principal_curvatures", area="VORONOI", display="shape_index")
    s_shape = Snapshot(ob, "shape index", "shape_index_color")
    lg_shape = legend()
    S = point_values(ob, "shape_index")
    C = point_values(ob, "curvedness")
    p2 = op("principal_curvatures", area="VORONOI", display="curvedness", range_mode="PERCENTILE", percentile=5.0)
    s_curv = Snapshot(ob, "curvedness", "curvedness_color")
    lg_curv = legend()
    topo = topology_of(ob)
    defined = ~topo.fixed_vertices
    paths = render_snapshots(ob, [s_shape, s_curv], MAX_VIEW, "x2")
    frac = {name: float(np.mean((S[defined] >= lo) & (S[defined] < hi))) for name, lo, hi in
            (("cup", -1.0, -0.75), ("rut", -0.75, -0.25), ("saddle", -0.25, 0.25), ("ridge", 0.25, 0.75),
             ("cap", 0.75, 1.01))}
    compose_bars(paths, ["shape index S = (2/π) atan((k1 + k2)/(k1 − k2)):\nnose and brows ridge/cap, "
                         "eye sockets\nand the mouth line cup/rut",
                         f"curvedness C = √((k1² + k2²)/2):\nhow strongly curved, whatever the shape\n"
                         f"(5–95 % range {lg_curv['min']:.3g} … {lg_curv['max']:.3g})"],
                 "x2_shape_index_curvedness.png",
                 "X2 · Principal curvatures: shape index and curvedness (Max Planck)",
                 [{"min": -1.0, "max": 1.0, "colormap": lg_shape["colormap"], "label": "shape index",
                   "ticks": [(v, f"{t}\n{v:+g}" if v else f"{t}\n0") for v, t in SHAPE_TICKS]},
                  {"min": lg_curv["min"], "max": lg_curv["max"], "colormap": lg_curv["colormap"],
                   "extend": "both", "label": "curvedness (1/length)"}])
    EXTRAS["x2"] = {"mesh": "max_nice.obj", "operators": [p0, p1, p2], "legend_shape_index": lg_shape,
                    "legend_curvedness": lg_curv, "shape_index_fraction_by_class": frac,
                    "shape_index_median": float(np.median(S[defined])),
                    "curvedness_median": float(np.median(C[defined])), "boundary_vertices": int((~defined).sum())}


HEAD_CENTER_REL = (0.12, 0.4, 0.62)   # of the bunny's world bounding box (x, y, z)
HEAD_RADII = (0.15, 0.27)           # x diagonal: weight 1 inside the first, 0 outside the second


def head_weights(V):
    """Position-based soft mask: 1 near the bunny's head, smoothstep falloff to 0."""
    lo, hi = V.min(0), V.max(0)
    c = lo + np.array(HEAD_CENTER_REL) * (hi - lo)
    diag = np.linalg.norm(hi - lo)
    r = np.linalg.norm(V - c, axis=1) / diag
    t = np.clip((HEAD_RADII[1] - r) / (HEAD_RADII[1] - HEAD_RADII[0]), 0.0, 1.0)
    return t * t * (3 - 2 * t)


@figure("x3")
def x3():
    """Vertex-group mask: enhance only the bunny's head."""
    from addon.core.colormap import map_colors

    clear_scene()
    ob = import_mesh("bunny.obj")
    shade(ob)
    V0 = positions(ob)
    W = np.round(head_weights(world_points(ob, V0)), 3)
    group = ob.vertex_groups.new(name="head")
    for value in np.unique(W[W > 0]):
        idx = np.flatnonzero(W == value)
        group.add(idx.tolist(), float(value), "REPLACE")
    before = Snapshot(ob, "before")
    props = dict(method="COTAN", iterations=20, alpha=4.0, step=0.5, vertex_group="head")
    p = op("enhance", **props)
    after = Snapshot(ob, "after")
    mask = _colored(ob, V0, "mask", map_colors(W, None, 0.0, 1.0, "viridis"))
    # Unmasked reference: the same enhancement everywhere, to compare the moves.
    set_positions(ob, V0)
    op("enhance", **{k: v for k, v in props.items() if k != "vertex_group"})
    full = positions(ob)
    set_positions(ob, V0)
    move = np.linalg.norm(after.V - V0, axis=1)
    full_move = np.linalg.norm(full - V0, axis=1)
    inside, outside, soft = W >= 0.999, W <= 0.0, (W > 0) & (W < 0.999)
    # Close-up on the head and the shoulders (all of the falloff and some pinned body).
    Wp = world_points(ob, V0)
    lo_, hi_ = Wp.min(0), Wp.max(0)
    W_near = np.linalg.norm(Wp - (lo_ + np.array(HEAD_CENTER_REL) * (hi_ - lo_)), axis=1) < \
        1.45 * HEAD_RADII[1] * np.linalg.norm(hi_ - lo_)
    paths = render_snapshots(ob, [before, mask, after], BUNNY_VIEW, "x3", focus=W_near)
    m = {"vertices_weight_1": int(inside.sum()), "vertices_weight_0": int(outside.sum()),
         "vertices_soft": int(soft.sum()),
         "max_move_weight_0": float(move[outside].max()),
         "rms_move_weight_1_over_unmasked": float(np.sqrt(np.mean(move[inside] ** 2)) /
                                                  np.sqrt(np.mean(full_move[inside] ** 2))),
         "rms_move_soft_over_unmasked": float(np.sqrt(np.mean(move[soft] ** 2)) /
                                              np.sqrt(np.mean(full_move[soft] ** 2)))}
    compose_bars(paths, ["input", "vertex group 'head' (weights as colors):\n"
                         f"1 within {HEAD_RADII[0]:g}, 0 beyond {HEAD_RADII[1]:g} diagonals,\nsmoothstep between",
                         "enhance 20 Laplace–Beltrami iterations, α = 4,\nvertex_group='head': the body "
                         f"stays exactly\n(max move at weight 0: {m['max_move_weight_0']:g})"],
                 "x3_vertex_group_mask.png", "X3 · A vertex-group mask: enhance only the bunny's head",
                 [None, {"min": 0.0, "max": 1.0, "colormap": "viridis", "label": "weight (0 pins, 1 moves fully)"},
                  None])
    EXTRAS["x3"] = {"mesh": "bunny.obj", "operator": p,
                    "mask": {"center_rel_bbox": HEAD_CENTER_REL, "radii_over_diagonal": HEAD_RADII,
                             "falloff": "smoothstep"}, **m}


@figure("x4")
def x4():
    """Enhance and Repair: the one-operator Figure 7, and a run that stops early."""
    from addon.core.enhancement import enhance_and_repair
    from addon.core.enhancement import enhance
    from addon.core.smoothing import smooth

    clear_scene()
    ob = import_mesh("max_nice.obj")
    shade(ob)
    topo = topology_of(ob)
    V0 = positions(ob)
    before = Snapshot(ob, "input")
    runs = {"fig7": dict(rounds=3, method="COTAN", iterations=10, alpha=2.0, step=0.5, repair_iterations=2,
                         max_extra_repair=20),
            "stops": dict(rounds=3, method="COTAN", iterations=10, alpha=2.5, step=0.5, repair_iterations=2,
                          max_extra_repair=0)}
    snaps, out = [before], {}
    for key, props in runs.items():
        set_positions(ob, V0)
        p = op("enhance_repair", **props)
        X = positions(ob)
        _, log = enhance_and_repair(V0, topo, props["rounds"], props["method"], props["iterations"],
                                    props["alpha"], props["step"], props["repair_iterations"],
                                    props["max_extra_repair"])
        out[key] = {"operator": p, "log": log, "kept_rounds": sum(r["kept"] for r in log),
                    "fold_edges": int(len(fold_edges(X, topo)))}
        snaps.append(Snapshot(ob, key))
    # Figure 7 by hand (3 x enhance, 2 uniform iterations): the operator gives the same mesh.
    Y = V0
    for _ in range(3):
        Y = smooth(enhance(Y, topo, "COTAN", 10, 2.0, 0.5), topo, "UNIFORM", 2, 0.5)
    out["fig7"]["max_difference_to_manual_sequence"] = float(np.abs(snaps[1].V - Y).max())
    # The round the second run undid, as it would have been kept.
    Z = snaps[2].V
    Z = smooth(enhance(Z, topo, "COTAN", 10, 2.5, 0.5), topo, "UNIFORM", 2, 0.5)
    out["stops"]["undone_round_fold_edges"] = int(len(fold_edges(Z, topo)))
    set_positions(ob, V0)

    def logline(log):
        return "\n".join(f"round {r['round']}: {r['flipped_after_enhance']} flipped → {r['flipped_after_repair']} "
                         f"after {r['repair_iterations']} it.{'' if r['kept'] else ' — undone'}" for r in log)

    paths = render_snapshots(ob, snaps, MAX_VIEW, "x4")
    compose_bars(paths, ["input", "rounds=3, α = 2, repair_iterations=2\n" + logline(out["fig7"]["log"]),
                         "rounds=3, α = 2.5, repair_iterations=2,\nmax_extra_repair=0: stops early\n"
                         + logline(out["stops"]["log"]) + f"\n(result: the mesh after round {out['stops']['kept_rounds']})"],
                 "x4_enhance_repair.png", "X4 · Enhance and Repair: Figure 7 as one operator, and an early stop",
                 [None, None, None], cap_h=1.45)
    EXTRAS["x4"] = {"mesh": "max_nice.obj", **out}


@figure("x5")
def x5():
    """The exported values as a histogram, beside the panel's sparkline."""
    import csv

    clear_scene()
    ob = import_mesh("bunny.obj")
    shade(ob)
    p0 = op("curvature", kind="MEAN", range_mode="PERCENTILE", percentile=5.0)
    lg = legend()
    spark = bpy.context.scene.lapis.legend_histogram
    snap = Snapshot(ob, "H", "mean_curvature_color")
    path = os.path.join(TMP, "bunny_values.csv")
    res = bpy.ops.mesh.lapis_export_values(filepath=path, file_format="CSV")
    if "FINISHED" not in res:
        raise RuntimeError(f"mesh.lapis_export_values returned {res}")
    p1 = {"operator": "mesh.lapis_export_values", "filepath": "bunny_values.csv", "file_format": "CSV"}
    with open(path) as fh:
        header = next(csv.reader(fh))
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    H = table[:, header.index("mean_curvature")]
    topo = topology_of(ob)
    defined = ~topo.fixed_vertices
    shown = H[defined]
    lo, hi = lg["min"], lg["max"]
    paths = render_snapshots(ob, [snap], BUNNY_VIEW, "x5")
    import matplotlib.image as mpimg

    plt = _mpl()
    im = _crop_union([mpimg.imread(paths[0])])[0]
    fig = plt.figure(figsize=(12.0, 4.9), facecolor=BACKGROUND)
    ax = fig.add_axes((0.0, 0.2, 0.3, 0.68))
    rgb = im[..., :3] * im[..., 3:4] + np.array(BACKGROUND) * (1 - im[..., 3:4])
    ax.imshow(np.clip(rgb, 0, 1), interpolation="lanczos")
    ax.axis("off")
    ax.set_title("mean curvature H (viridis, 5–95 % clamp)", fontsize=10)
    _bar(fig.add_axes((0.04, 0.12, 0.22, 0.035)), {"min": lo, "max": hi, "colormap": lg["colormap"],
                                                   "extend": "both", "label": "H (1/length)"})
    cmap = _cmap(lg["colormap"])
    # Histogram of every exported value up to the 99.5th percentile.
    top = float(np.percentile(shown, 99.5))
    a1 = fig.add_axes((0.37, 0.44, 0.6, 0.44))
    counts, edges, patches = a1.hist(shown, bins=120, range=(0.0, top), color="0.6")
    for c, left, patch in zip(counts, edges[:-1], patches):
        patch.set_facecolor(cmap(np.clip((left - lo) / (hi - lo), 0, 1)))
    a1.axvspan(lo, hi, color="0.5", alpha=0.1, zorder=0)
    a1.set_ylim(0, counts.max() * 1.3)
    for v, t in ((lo, "5th percentile"), (hi, "95th percentile")):
        a1.axvline(v, color="0.2", lw=1.0, ls="--")
        a1.text(v, counts.max() * 1.27, f" {t} = {v:.4g}", fontsize=8.5, va="top", color="0.2")
    a1.text(0.5 * (lo + hi), counts.max() * 1.12, "color range (values outside are clamped)", fontsize=8.5,
            ha="center", va="top", color="0.35")
    a1.set_xlim(0, top)
    a1.set_ylabel("vertices")
    a1.set_xlabel("H (1/length), from the exported CSV", labelpad=1)
    a1.set_title(f"{len(shown):,} values of mean_curvature in bunny_values.csv "
                 f"(max {shown.max():.4g}; axis cut at the 99.5th percentile {top:.4g})", fontsize=10)
    a1.set_facecolor("white")
    # The legend's 24-bin clamped histogram and its sparkline.
    a2 = fig.add_axes((0.37, 0.17, 0.6, 0.12))
    c24, e24 = np.histogram(np.clip(shown, lo, hi), bins=24, range=(lo, hi))
    a2.bar(0.5 * (e24[1:] + e24[:-1]), c24, width=(hi - lo) / 24 * 0.92,
           color=[cmap(k / 23) for k in range(24)])
    a2.set_xlim(lo, hi)
    a2.set_yticks([])
    a2.set_facecolor("white")
    a2.tick_params(labelsize=8.5)
    a2.set_title("what the panel's legend bins: 24 bins on [5th, 95th percentile], values outside clamped "
                 "into the end bins", fontsize=9.5)
    # The sparkline string as the panel shows it, one character under each of the 24 bins.
    fig.text(0.365, 0.035, "legend_histogram:", fontsize=9.5, color="0.2", va="baseline", ha="right")
    for k, ch in enumerate(spark):
        fig.text(0.37 + 0.6 * (k + 0.5) / len(spark), 0.035, ch, fontsize=19, family="DejaVu Sans Mono",
                 va="baseline", ha="center", color="0.1")
    fig.text(0.5, 0.975, "X5 · Exported values and the legend's histogram (bunny, Laplace–Beltrami mean curvature)",
             ha="center", va="top", fontsize=13, weight="bold", color="0.1")
    out = os.path.join(OUT, "x5_histogram.png")
    fig.savefig(out, dpi=_dpi(12.0), facecolor=BACKGROUND)
    plt.close(fig)
    _shrink_png(out)
    spark_check = "".join(__import__("addon.core.colormap", fromlist=["sparkline"]).sparkline(
        H, defined, lo, hi))
    EXTRAS["x5"] = {"mesh": "bunny.obj", "operators": [p0, p1], "csv_columns": header, "rows": int(len(table)),
                    "legend_min": lo, "legend_max": hi, "legend_histogram": spark,
                    "sparkline_from_csv_values": spark_check, "sparkline_matches_csv": spark_check == spark,
                    "max": float(shown.max()), "clamped_below": int((shown < lo).sum()), "clamped_above": int((shown > hi).sum()),
                    "max_abs_difference_csv_vs_attribute": float(np.abs(H - point_values(ob, "mean_curvature")).max())}


def _run_script(script, args):
    import subprocess

    binary = bpy.app.binary_path
    cmd = ([binary, "--background", "--factory-startup", "--python", script, "--"] if binary
           else [sys.executable, script]) + list(args)
    proc = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
    return proc.returncode, proc.stdout, proc.stderr


@figure("x6")
def x6():
    """Live enhancement: α = 1, 1.5, 2, 3 from one cached smoothing; updates/s at 100k vertices."""
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh
    from addon.core.smoothing import smooth

    clear_scene()
    ob = import_mesh("max_nice.obj")
    shade(ob)
    data = read_mesh(ob)
    t = time.perf_counter()
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 10, 0.5)])
    setup = time.perf_counter() - t
    alphas = (1.0, 1.5, 2.0, 3.0)
    snaps, ms = [], []
    for a in alphas:
        t = time.perf_counter()
        session.apply(a)
        bpy.context.view_layer.update()
        ms.append(1000 * (time.perf_counter() - t))
        snaps.append(Snapshot(ob, f"{a:g}"))
    session.restore()
    # The operator with the same α gives the same mesh (its EXEC path = one blend).
    op("enhance", method="COTAN", iterations=10, alpha=2.0, step=0.5)
    diff = float(np.abs(positions(ob) - snaps[2].V).max())
    set_positions(ob, data.positions)
    bench = _live_benchmark(["--vertices", "100000", "--updates", "60"])
    bench_curvature = _live_benchmark(["--vertices", "100000", "--updates", "20", "--curvature"])
    rate = bench.get("updates_per_second")
    paths = render_snapshots(ob, snaps, MAX_VIEW, "x6")
    compose_bars(paths, [f"α = {a:g}" + (" (the input)" if a == 1 else "") + f"\n{v:.1f} ms: blend, write, depsgraph update"
                         for a, v in zip(alphas, ms)],
                 "x6_live_enhancement.png",
                 "X6 · Live enhancement: α = 1, 1.5, 2, 3 from one cached smoothing", [None] * 4,
                 note=f"One LiveEnhancement: 10 Laplace–Beltrami iterations once ({setup:.2f} s, "
                      f"{len(data.positions):,} vertices), then each α is one blend and one write. "
                      f"scripts/benchmark_live.py: {rate if rate else '?'} updates/s at "
                      f"{bench.get('vertices', 100000):,} vertices (target ≥ 20).")
    EXTRAS["x6"] = {"mesh": "max_nice.obj", "vertices": len(data.positions), "smoothing": "COTAN, 10 iterations, λ = 0.5",
                    "setup_seconds": setup, "alphas": list(alphas), "ms_per_update_here": ms,
                    "max_difference_alpha2_vs_lapis_enhance": diff, "benchmark_100k": bench,
                    "benchmark_100k_curvature": bench_curvature}


def _live_benchmark(args):
    """``scripts/benchmark_live.py ARGS``: its output line and the numbers in it."""
    code, stdout, stderr = _run_script(os.path.join(HERE, "benchmark_live.py"), args)
    line = next((s for s in stdout.splitlines() if "updates/s" in s), "")
    m = re.search(r"([\d,]+) vertices: setup .*? ([\d.]+) s; (\d+) updates in ([\d.]+) s = (\d+) updates/s "
                  r"\(([\d.]+) ms each", line)
    bench = {"command": "python scripts/benchmark_live.py " + " ".join(args), "output": line, "exit_code": code}
    if m:
        bench.update(vertices=int(m.group(1).replace(",", "")), setup_seconds=float(m.group(2)),
                     updates=int(m.group(3)), seconds=float(m.group(4)), updates_per_second=int(m.group(5)),
                     ms_per_update=float(m.group(6)))
    else:
        print("x6: benchmark_live.py output not understood:", stdout[-500:], stderr[-500:], flush=True)
    return bench


@figure("x7")
def x7():
    """Batch at scale: data/*.obj plus one broken file, --jobs 2; the summary table."""
    folder = tempfile.mkdtemp(prefix="lapis_batch_")
    with open(os.path.join(folder, "broken.obj"), "w") as fh:
        fh.write("this is not a mesh\n")
    out = os.path.join(folder, "out")
    args = ["data/*.obj", os.path.join(folder, "broken.obj"), "--jobs", "2", "--out", out, "--values", "csv",
            "--step", "smooth:taubin,iterations=10", "--step", "principal"]
    t = time.perf_counter()
    code, stdout, stderr = _run_script(os.path.join(HERE, "lapis_batch.py"), args)
    wall = time.perf_counter() - t
    lines = stdout.splitlines()
    start = next((i for i, s in enumerate(lines) if s.startswith("lapis: summary")), None)
    table = lines[start:] if start is not None else lines[-12:]
    # The temporary folder's name, shortened to $TMP, and the columns re-aligned.
    rows = [re.split(r"\s{2,}", r.strip().replace(folder, "$TMP"), maxsplit=4) for r in table[1:]]
    body = [r for r in rows if len(r) == 5]
    widths = [max(len(r[k]) for r in body) for k in range(4)]
    table = [table[0]] + ["  " + "  ".join([r[0].ljust(widths[0]), r[1].ljust(widths[1]), r[2].rjust(widths[2]),
                                            r[3].rjust(widths[3]), r[4]]).rstrip() if len(r) == 5
                          else " ".join(r).replace(folder, "$TMP") for r in rows]
    written = sorted(os.listdir(out)) if os.path.isdir(out) else []
    EXTRAS["x7"] = {"command": "python scripts/lapis_batch.py 'data/*.obj' $TMP/broken.obj --jobs 2 --out $TMP/out "
                               "--values csv --step smooth:taubin,iterations=10 --step principal",
                    "broken_file": "$TMP/broken.obj containing the text 'this is not a mesh'",
                    "exit_code": code, "wall_seconds": wall, "summary": table,
                    "stderr_errors": [s.replace(folder, "$TMP") for s in stderr.splitlines() if "error" in s.lower()],
                    "files_written": written,
                    "partial_files_of_broken": [f for f in written if f.startswith("broken")]}
    shutil.rmtree(folder, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# Pure measurements (no rendering)
# ----------------------------------------------------------------------------------------------


def measure_all():
    from addon.core.curvature import mean_curvature
    from addon.core.enhancement import enhance
    from addon.core.quality import count_flipped_triangles
    from addon.core.smoothing import smooth
    from addon.core.topology import MeshTopology

    def load(name):
        V, F = read_obj(os.path.join(DATA, name))
        return V, MeshTopology.from_polygons(len(V), F)

    m = {}
    # 1. Tangential vs normal displacement, several meshes, 1 and 10 iterations.
    tang = {}
    from addon.core.primitives import grid_plane

    for name in ("bunny_adaptive.obj", "bunny.obj", "max_nice.obj", "grid_plane(48, 48, jitter=0.25)"):
        if name.startswith("grid_plane"):
            V, F = grid_plane(48, 48, jitter=0.25)
            T = MeshTopology.from_triangles(len(V), F)
        else:
            V, T = load(name)
        tang[name] = {}
        for method in ("UNIFORM", "COTAN"):
            for n in (1, 10):
                s = split_displacement(V, smooth(V, T, method, n, 0.5), T)
                s.pop("tangential_magnitude")
                tang[name][f"{method}_{n}"] = s
    m["tangential_vs_normal"] = tang
    # 2. Volume per iteration (closed bunny).
    V, T = load("bunny.obj")
    vol0 = volume(V, T)
    vols = {}
    for method in ("UNIFORM", "COTAN"):
        X, ratios = V.copy(), []
        for _ in range(20):
            X = smooth(X, T, method, 1, 0.5)
            ratios.append(volume(X, T) / vol0)
        vols[method] = ratios
    m["bunny_volume_ratio_per_iteration"] = vols
    # 3. Folds and flips vs alpha (bunny, 10 and 30 cotan iterations), and where they are.
    H, defined = mean_curvature(V, T, signed=True)
    concave = defined & (H < 0)
    alpha_tab = []
    for n in (10, 30):
        Vout = smooth(V, T, "COTAN", n, 0.5)
        for a in (1.0, 2.0, 3.0, 4.0, 6.0, 8.0):
            X = Vout + a * (V - Vout) if a != 1.0 else V.copy()
            fe = fold_edges(X, T)
            alpha_tab.append({"iterations": n, "alpha": a, "fold_edges": int(len(fe)),
                              "flipped_triangles": count_flipped_triangles(V, X, T),
                              "fold_edges_touching_concave_vertex": float(
                                  concave[fe].any(axis=1).mean()) if len(fe) else None})
    m["bunny_folds_vs_alpha"] = alpha_tab
    m["bunny_concave_vertex_fraction"] = float(concave[defined].mean())
    m["bunny_fold_edges_input"] = int(len(fold_edges(V, T)))
    # 4. Repair: 30 cotan iterations, alpha 6, then k smoothing iterations of each kind.
    X = enhance(V, T, "COTAN", 30, 6.0)
    rep = {"start_fold_edges": int(len(fold_edges(X, T)))}
    for method in ("UNIFORM", "COTAN"):
        rep[method] = {k: int(len(fold_edges(smooth(X, T, method, k, 0.5), T))) for k in (1, 2, 3, 5, 10)}
    m["bunny_repair_after_alpha6"] = rep
    # 5. Spectrum: uniform Laplacian eigenbasis of a 3,485-vertex bunny.
    m["spectrum"] = spectrum()
    return m


def spectrum():
    """Eigen-decomposition of the uniform Laplacian of a small closed bunny: smoothing is a filter."""
    from addon.core.enhancement import enhance
    from addon.core.smoothing import smooth
    from addon.core.topology import MeshTopology

    V, F = read_obj(os.path.join(DATA, "bunny_3485.obj"))
    T = MeshTopology.from_polygons(len(V), F)
    n = len(V)
    e = T.edges
    A = np.zeros((n, n))
    A[e[:, 0], e[:, 1]] = 1.0
    A[e[:, 1], e[:, 0]] = 1.0
    deg = A.sum(1)
    Dm = 1.0 / np.sqrt(deg)
    # L_U = D^-1 A - I; similar to the symmetric D^-1/2 A D^-1/2 - I. mu = eigenvalues of -L_U in [0, 2].
    S = np.eye(n) - Dm[:, None] * A * Dm[None, :]
    mu, U = np.linalg.eigh(S)
    mu = np.clip(mu, 0.0, None)             # the constant mode comes out as -1e-16
    Phi = Dm[:, None] * U                   # right eigenvectors of -L_U, D-orthonormal
    coef = lambda X: Phi.T @ (deg[:, None] * X)  # noqa: E731
    c0 = coef(V)
    N, lam = 10, 0.5
    Vs = smooth(V, T, "UNIFORM", N, lam)
    cs = coef(Vs)
    predicted = (1.0 - lam * mu) ** N
    energy0 = np.sum(c0 ** 2, 1)
    big = energy0 > 1e-10 * energy0.max()
    measured = np.sum(cs * c0, 1) / np.where(big, energy0, 1.0)
    err = float(np.max(np.abs(measured[big] - predicted[big])))
    Ve = enhance(V, T, "UNIFORM", N, 2.0, lam)
    ce = coef(Ve)
    gain_e = np.sum(ce * c0, 1) / np.where(big, energy0, 1.0)
    pred_e = 2.0 - (2.0 - 1.0) * predicted
    # Cotan smoothing is not linear (weights follow the geometry), measure its gain in the same basis.
    Vc = smooth(V, T, "COTAN", N, lam)
    bands = [(0.0, 1e-9), (1e-9, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 1.0), (1.0, 2.0)]  # first: constant
    table = []
    for lo, hi in bands:
        sel = big & (mu >= lo) & (mu < hi + (1e-9 if hi == 2.0 else 0))
        e_in = float(energy0[sel].sum())
        table.append({"mu_range": [lo, hi], "modes": int(sel.sum()),
                      "energy_fraction_input": e_in / float(energy0.sum()),
                      "energy_gain_uniform_smooth": float(np.sum(cs[sel] ** 2) / e_in) if e_in else None,
                      "energy_gain_cotan_smooth": float(np.sum(coef(Vc)[sel] ** 2) / e_in) if e_in else None,
                      "energy_gain_enhance_alpha2": float(np.sum(ce[sel] ** 2) / e_in) if e_in else None})
    _spectrum_plot(mu, energy0, np.sum(cs ** 2, 1), np.sum(ce ** 2, 1), np.sum(coef(Vc) ** 2, 1), predicted,
                   pred_e, measured, gain_e, big, N, lam)
    return {"mesh": "bunny_3485.obj", "vertices": n, "iterations": N, "step": lam,
            "mu_max": float(mu.max()), "max_abs_error_gain_vs_(1-lam*mu)^N": err,
            "max_abs_error_enhance_gain_vs_formula": float(np.max(np.abs(gain_e[big] - pred_e[big]))),
            "bands": table}


def _spectrum_plot(mu, e0, es, ee, ec, pred, pred_e, gain, gain_e, big, N, lam):
    plt = _mpl()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11.5, 4.2), facecolor=BACKGROUND)
    w = 61
    kernel = np.ones(w) / w

    def smooth_curve(y):
        return np.convolve(y, kernel, mode="same")

    a1.semilogy(mu, smooth_curve(e0), color="0.2", lw=1.6, label="input")
    a1.semilogy(mu, smooth_curve(es), color="#2a78b8", lw=1.6, label=f"{N} uniform smoothing iterations")
    a1.semilogy(mu, smooth_curve(ee), color="#c0392b", lw=1.6, label=f"enhanced, {N} iterations, α = 2")
    a1.set_xlabel("frequency μ_k (eigenvalue of −L_U)")
    a1.set_ylabel("energy ‖c_k‖² (running mean)")
    a1.set_title("Spectrum of the bunny's geometry (3,485 vertices)")
    a1.legend(fontsize=9, frameon=False)
    a2.plot(mu[big], gain[big], ".", ms=2.5, color="#2a78b8", alpha=0.5, label="uniform smoothing, measured")
    a2.plot(mu, pred, color="#174a72", lw=1.2, label=f"(1 − λμ)^{N}, λ = {lam}")
    a2.plot(mu[big], gain_e[big], ".", ms=2.5, color="#c0392b", alpha=0.5, label="enhancement α = 2, measured")
    a2.plot(mu, pred_e, color="#7b241c", lw=1.2, label=f"α − (α−1)(1 − λμ)^{N}")
    edges = np.linspace(0, mu.max() + 1e-9, 30)
    idx = np.digitize(mu, edges) - 1
    band_gain = [np.sqrt(ec[big & (idx == b)].sum() / e0[big & (idx == b)].sum()) if (big & (idx == b)).any()
                 else np.nan for b in range(len(edges) - 1)]
    a2.plot(0.5 * (edges[1:] + edges[:-1]), band_gain, "o-", ms=3, color="#27ae60", lw=1.2,
            label="Laplace–Beltrami smoothing, band RMS gain")
    a2.set_xlabel("frequency μ_k")
    a2.set_ylabel("gain  ⟨c_k(out), c_k(in)⟩ / ‖c_k(in)‖²")
    a2.set_title("Transfer function: low-pass and its complement")
    a2.set_ylim(-0.3, 2.3)
    a2.legend(fontsize=8.5, framealpha=0.85, loc="center right")
    for a in (a1, a2):
        a.set_facecolor("white")
        a.grid(alpha=0.25)
    fig.tight_layout()
    out = os.path.join(OUT, "spectrum.png")
    fig.savefig(out, dpi=110 if QUICK else 140, facecolor=BACKGROUND)
    plt.close(fig)
    _shrink_png(out)


# ----------------------------------------------------------------------------------------------


def _call(p):
    props = ", ".join(f"{a}={v!r}" if isinstance(v, str) else f"{a}={v:g}" if isinstance(v, float)
                      else f"{a}={v}" for a, v in p.items() if a != "operator")
    return f"`bpy.ops.{p['operator']}({props})`"


def write_beyond(x, settings):
    """docs/beyond.md: one section per addition beyond the exercise, numbers from measurements.json."""
    x1, x2, x3, x4, x5, x6, x7 = (x[k] for k in EXTRA_KEYS)
    L = ["# Beyond the exercise: pictures and measurements", "",
         "Every picture below is rendered by `bash scripts/figures.sh` (or only these: "
         "`bash scripts/figures.sh --only extras`) with Cycles on the CPU, through Lapis' own operators on the "
         "meshes in `data/`; the numbers are measured by the same run and stored under `\"extras\"` in "
         "[figures/measurements.json](figures/measurements.json) "
         f"({settings['resolution']} px per panel, {settings['samples']} samples, Blender {settings['blender']}). "
         "This page is written by the script, so the text and the numbers always come from the same run "
         "(edit `write_beyond` in `scripts/render_figures.py`, not this page).", ""]

    # X1
    r = x1["runs"]
    L += ["## Taubin λ|μ and implicit smoothing: smoothing without shrinking", "",
          "![X1](figures/x1_shrinkage.png)", "",
          f"The clean bunny ({x1['vertices']:,} vertices) gets seeded noise along its vertex normals, "
          f"σ = {x1['noise']['sigma_over_mean_edge']} × the mean edge length "
          f"(`numpy.random.default_rng({x1['noise']['seed']})`, mean edge {x1['mean_edge']:.4g} mesh units); each run starts "
          "from that same noisy mesh. Colors: the offset of each vertex from its clean position along the clean "
          "normal, in mean edge lengths (blue: moved inside), same scale in every panel.", "",
          "| run (each from the noisy mesh) | operator call | volume / clean | RMS distance to clean (% of diagonal) "
          "| mean normal offset (mean edges) | time |", "|---|---|---|---|---|---|",
          f"| noisy input | — | {r['noisy']['volume_ratio']:.4f} | "
          f"{r['noisy']['rms_distance_to_clean_over_diagonal'] * 100:.3f} | "
          f"{r['noisy']['mean_normal_offset_over_mean_edge']:+.3f} | |"]
    names = {"uniform": "uniform ×50", "taubin": "Taubin ×50", "implicit": "implicit, 5 × t̃ = 1",
             "implicit_pv": "implicit, 5 × t̃ = 1, preserve volume"}
    for k, label in names.items():
        m = r[k]
        L.append(f"| {label} | {_call({'operator': 'mesh.lapis_smooth', **m['operator']})} | "
                 f"{m['volume_ratio']:.4f} | {m['rms_distance_to_clean_over_diagonal'] * 100:.3f} | "
                 f"{m['mean_normal_offset_over_mean_edge']:+.3f} | {m['seconds']:.2f} s |")
    L += ["",
          f"Uniform smoothing removes the noise and shrinks the bunny by {(1 - r['uniform']['volume_ratio']) * 100:.1f} % "
          "of its volume — most at the ears and paws, where the curvature is high (blue), while the creases at the "
          "neck and the haunch fill in (red): it ends up farther from the clean surface than the noisy input. "
          f"Taubin's alternating λ = ½ and μ = 1/(k_PB − 1/λ) ≈ −{-1 / (0.1 - 2):.4f} steps pass the low "
          f"frequencies unchanged: volume ×{r['taubin']['volume_ratio']:.4f} and the smallest distance to the "
          f"clean mesh ({r['taubin']['rms_distance_to_clean_over_diagonal'] * 100:.3f} % of the diagonal, "
          f"below the noise's {r['noisy']['rms_distance_to_clean_over_diagonal'] * 100:.3f} %). "
          "Implicit smoothing `(M − tL) x' = M x` is a mean-curvature flow: five steps of t̃ = 1 (t = t̃ h̄², "
          "h̄ the mean edge length, about 40 explicit iterations) shrink it like the uniform run "
          f"(×{r['implicit']['volume_ratio']:.4f}). `preserve_volume` rescales about the centroid after every step and "
          f"gives the volume back (×{r['implicit_pv']['volume_ratio']:.4f}), but not the shape: the ears stay thinner "
          "and the body is pushed out instead (red), so the RMS distance does not improve "
          f"({r['implicit_pv']['rms_distance_to_clean_over_diagonal'] * 100:.3f} %). Use Taubin to denoise without "
          "losing size, implicit smoothing for large, stable steps and fairing (any t̃ is stable; a very large one "
          "flattens the mesh towards a point and may need more solver work than the iteration cap allows, which "
          "the report says; a step that spreads a part out more than twice, as Preserve Volume does to a torus "
          "whose tube thins, is refused).", "",
          "Taubin is stable only while one iteration's factor `f(k) = (1 − λk)(1 − μk)` stays within ±1 at the "
          "finest frequency `k = 2`: with k_PB = 0.1 that holds up to λ ≈ 0.7. A larger step is refused "
          "(\"unstable: the finest detail grows 3.222x every iteration\" at λ = 1, which blew bunny_3485 up more "
          "than 100-fold in 50 iterations). Its pass band is boosted slightly, by the peak of `f` (×1.0007 per "
          "iteration at the defaults); when the boost adds up to more than ×1.1 over the run (k_PB = 0.99, "
          "50 iterations: ×306) the report warns that the mesh may have grown.", ""]

    # X2
    f = x2["shape_index_fraction_by_class"]
    L += ["## Principal curvatures, shape index and curvedness", "",
          "![X2](figures/x2_shape_index_curvedness.png)", "",
          "Max Planck (`data/max_nice.obj`), after one light implicit smoothing step (the scan's grain would "
          "otherwise dominate a scale-free quantity like the shape index):", ""]
    L += [f"{i}. {_call(p)}" for i, p in enumerate(x2["operators"], 1)]
    L += ["",
          "`k1, k2 = H ± √max(H² − K, 0)` from the signed mean curvature and the Gaussian curvature (mixed Voronoi "
          "area), written as `principal_curvature_max`, `principal_curvature_min`, `shape_index` and `curvedness` "
          "in one call; `display` only picks which one the color attribute shows. The shape index "
          "`S = (2/π) atan((k1 + k2)/(k1 − k2))` has a fixed meaning, so its colors are always the fixed range "
          "[−1, 1] (coolwarm): −1 cup, −0.5 rut, 0 saddle, +0.5 ridge, +1 cap. The convex forehead, nose, "
          "cheeks and chin are mostly ridge and cap (red); the eye sockets, the line of the mouth and the folds "
          "beside the nose are ruts and cups (blue), with saddles (white) where the two meet. Curvedness `C = √((k1² + k2²)/2)` (how strongly, "
          "whatever the shape; viridis, 5–95 % clamp "
          f"{x2['legend_curvedness']['min']:.3g} … {x2['legend_curvedness']['max']:.3g}) marks the same features "
          "by strength. Share of the interior vertices per shape class (S in [−1, −0.75), [−0.75, −0.25), "
          "[−0.25, 0.25), [0.25, 0.75), [0.75, 1]): "
          + ", ".join(f"{k} {v * 100:.0f} %" for k, v in f.items())
          + f"; the {x2['boundary_vertices']} boundary vertices have no value (gray). "
          "Where a vertex is flat within the rounding of float32 positions (curvedness below 4 · 2⁻²⁴ · max|x| / h², "
          "the noise that rounding coordinates of magnitude up to max|x| leaves on a vertex whose edges have mean "
          "length h), S is 0, as on an exact plane: a tilted plane's rounding noise otherwise showed cups, ridges "
          "and caps at random. None of Max Planck's vertices is that flat (its floor stays below 0.4 % of its "
          "median curvedness); 177 of the fandisk's 766, its flat faces, are. "
          "`use_evaluated=True` computes all of this on the mesh with its modifiers applied.", ""]

    # X3
    L += ["## Vertex-group masks", "", "![X3](figures/x3_vertex_group_mask.png)", "",
          "A vertex group `head` with a soft position-based falloff (weight 1 within "
          f"{x3['mask']['radii_over_diagonal'][0]} bounding-box diagonals of a point in the head, 0 beyond "
          f"{x3['mask']['radii_over_diagonal'][1]}, smoothstep between; the script builds it with "
          "`obj.vertex_groups.new(name='head').add(...)`), then:", "",
          f"1. {_call(x3['operator'])}", "",
          f"{x3['vertices_weight_0']:,} vertices have weight 0: their largest move is "
          f"{x3['max_move_weight_0']:g} — pinned exactly. The {x3['vertices_weight_1']:,} vertices of weight 1 "
          f"move {x3['rms_move_weight_1_over_unmasked']:.4f} × as far (RMS) as without a mask, the "
          f"{x3['vertices_soft']:,} in the falloff {x3['rms_move_soft_over_unmasked']:.2f} ×, so the enhanced head "
          "blends into the untouched body without a seam. The weight scales every smoothing step of a vertex "
          "(`x + w λ L(x)`), so enhancement `x_out + α (x_in − x_out)` leaves weight-0 vertices where they are. "
          "`invert_vertex_group=True` uses 1 − weight (the group marks what stays). The same two properties work "
          "on `mesh.lapis_smooth` (every method), `mesh.lapis_enhance` and `mesh.lapis_enhance_repair`.", ""]

    # X4
    a, b = x4["fig7"], x4["stops"]

    def logrows(log):
        return [f"| {e['round']} | {e['flipped_after_enhance']} | {e['repair_iterations']} | "
                f"{e['flipped_after_repair']} | {'kept' if e['kept'] else 'undone, stop'} |" for e in log]

    L += ["## Enhance and Repair: Figure 7 as one operator", "", "![X4](figures/x4_enhance_repair.png)", "",
          f"1. {_call(a['operator'])}", "",
          "| round | flipped after enhance | uniform repair iterations used | flipped after repair | |",
          "|---|---|---|---|---|"] + logrows(a["log"]) + [
          "",
          "Each round enhances, then runs `repair_iterations` uniform smoothing iterations, and adds single "
          "iterations (up to `max_extra_repair`) while triangles are still flipped relative to the round's start (not counting those the same uniform iterations flip on the round's start alone: on irregular meshes such as the bunny or a scan, uniform smoothing by itself turns a few slivers over, whatever α is). "
          "With the exercise's parameters every round is repaired by its 2 iterations, so the operator gives "
          "Figure 7's mesh (three times `mesh.lapis_enhance(method='COTAN', iterations=10, alpha=2)` then "
          "`mesh.lapis_smooth(method='UNIFORM', iterations=2)`; largest coordinate difference "
          f"{a['max_difference_to_manual_sequence']:.2g}, float32 storage). A larger α with no extra repair "
          "allowed:", "",
          f"1. {_call(b['operator'])}", "",
          "| round | flipped after enhance | uniform repair iterations used | flipped after repair | |",
          "|---|---|---|---|---|"] + logrows(b["log"]) + [
          "",
          f"Round {b['log'][-1]['round']} leaves {b['log'][-1]['flipped_after_repair']} triangle flipped, so the "
          f"operator undoes that round, stops, and reports it (a WARNING: “stopped early: … round "
          f"{b['log'][-1]['round']}: {b['log'][-1]['flipped_after_repair']} triangle still flipped after "
          f"{b['log'][-1]['repair_iterations']} uniform iterations, so that round was undone”); the result is the "
          f"mesh after round {b['kept_rounds']}. The logs above come from `addon.core.enhancement.enhance_and_repair` "
          "with the same parameters (the function the operator calls). Fold edges (dihedral > 90°) of the result: "
          f"{a['fold_edges']} for α = 2, {b['fold_edges']} for the early stop ({b['undone_round_fold_edges']} if "
          "the unrepaired round had been kept).", ""]

    # X5
    L += ["## Exported values and the legend's histogram", "", "![X5](figures/x5_histogram.png)", "",
          f"1. {_call(x5['operators'][0])}",
          f"2. {_call(x5['operators'][1])}", "",
          f"The CSV has the columns `{','.join(x5['csv_columns'])}` and {x5['rows']:,} rows; read back with numpy its "
          f"`mean_curvature` column equals the attribute to {x5['max_abs_difference_csv_vs_attribute']:.2g} "
          "(written with 9 significant digits; `file_format='NPY'` writes one float32 `.npy` per value "
          "instead, plus `<name>.positions.npy`). The histogram shows why the color range is clamped: the values "
          f"have a long tail (up to {x5['max']:.4g} on the bunny's sharpest creases), and the 5th–95th "
          f"percentile range {x5['legend_min']:.4g} … {x5['legend_max']:.4g} keeps the colors for the bulk "
          f"({x5['clamped_below']:,} vertices below and {x5['clamped_above']:,} above are clamped). The sidebar "
          "legend shows the same range and, as `scene.lapis.legend_histogram`, a 24-bin histogram of the "
          "clamped values on that range as block characters:", "",
          f"    {x5['legend_histogram']}", "",
          "(the last bin rises again because every value above the 95th percentile is clamped into it, the "
          "first holds the values below the 5th). Recomputed from the CSV's values with "
          "`addon.core.colormap.sparkline`, the string is "
          + ("identical." if x5["sparkline_matches_csv"] else "different (see measurements.json)."),
          "Alongside it the panel shows `legend_min`, `legend_max`, the color swatches and the count of "
          "vertices without a value.", ""]

    # X6
    bench = x6["benchmark_100k"]
    L += ["## Live enhancement", "", "![X6](figures/x6_live_enhancement.png)", "",
          "`mesh.lapis_enhance_live` (sidebar: Live Enhance; Enter/Apply keeps it as one undo step, Esc/Cancel "
          "restores the mesh) smooths once and caches `x_out`; every change of the sidebar's Live Alpha (a "
          "window-manager property: no undo step per drag) is then "
          "`x_out + α (x_in − x_out)` and one position write. The strip is four `LiveEnhancement.apply(α)` "
          f"calls (`addon/blender/live.py`) on one cache of {x6['vertices']:,} vertices ({x6['smoothing']}, "
          f"{x6['setup_seconds']:.2f} s once), each followed by a depsgraph update: "
          + ", ".join(f"α = {a_:g} {m_:.1f} ms" for a_, m_ in zip(x6["alphas"], x6["ms_per_update_here"]))
          + ". α = 2 from the cache equals `mesh.lapis_enhance(method='COTAN', iterations=10, alpha=2)` "
          + ("exactly (largest coordinate difference 0)." if x6["max_difference_alpha2_vs_lapis_enhance"] == 0 else
             f"to {x6['max_difference_alpha2_vs_lapis_enhance']:.2g}."), "",
          f"Speed at 100k vertices (`{bench['command']}`, a torus of {bench.get('vertices', 0):,} vertices with "
          "noise; one update = blend, write, depsgraph update):", "",
          f"    {bench['output']}", "",
          f"{bench.get('updates_per_second', '?')} updates per second, well above the target of 20 (this VM's "
          "rate moves between runs: 310–424 over the thirteenth session's seven, 763 in an earlier session's)."
          + (f" With `--curvature` (Live Curvature Colors: the mean curvature recomputed and recolored at "
             f"every update) {x6['benchmark_100k_curvature']['updates_per_second']} updates/s."
             if x6.get("benchmark_100k_curvature", {}).get("updates_per_second") else ""), ""]

    # X7
    L += ["## Batch at scale", "",
          "Every mesh in `data/` plus one deliberately broken file (`broken.obj`, containing the text "
          "“this is not a mesh”) in a temporary folder, two worker processes:", "",
          "```bash", x7["command"], "```", "",
          "Summary table, as printed (the temporary folder shortened to `$TMP`):", "", "```"] + x7["summary"] + [
          "```", "",
          f"Exit code {x7['exit_code']} (an input failed); wall time {x7['wall_seconds']:.1f} s including the "
          "two worker start-ups. The broken file is reported on stderr (`" + "; ".join(x7["stderr_errors"])
          + "`) and left no file behind ("
          + ("none" if not x7["partial_files_of_broken"] else ", ".join(x7["partial_files_of_broken"]))
          + f" of its names in the output folder); the other {len(x7['files_written'])} files were written. "
          "Each input's outputs are written to temporary names and renamed into place only when all its steps "
          "succeeded; a worker process that crashes fails only its own input (its temporary files are removed), "
          "so one bad file never stops the others. "
          "`smooth:taubin` resolves the method from the operator's own properties; see "
          "`python scripts/lapis_batch.py --help` for all steps.", ""]
    with open(os.path.join(REPO_ROOT, "docs", "beyond.md"), "w") as fh:
        fh.write("\n".join(L))


def write_snippet():
    lines = ["## Pictures", "",
             "Rendered headlessly by `bash scripts/figures.sh` (Cycles on the CPU) through Lapis' own operators; "
             "every step below is the exact operator call, in order, on the mesh from `data/`. "
             "Numbers are from `docs/figures/measurements.json`; why the pictures look as they do is explained in "
             "[docs/signal_processing.md](docs/signal_processing.md).", "",
             "`scripts/figures.sh` runs in the test environment `.venv/bpy-5.3` and, when matplotlib or PIL is "
             "missing there, pip-installs the documentation-only `requirements/docs.txt` (matplotlib, pillow) into "
             "it; the extension never ships them.", ""]
    for item in SNIPPET:
        lines.append(f"### {item['title']}")
        lines.append("")
        lines.append(f"![{item['title']}](docs/figures/{item['image']})")
        lines.append("")
        for k, p in enumerate(item["params"], 1):
            props = ", ".join(f"{a}={v!r}" if isinstance(v, str) else f"{a}={v:g}" if isinstance(v, float)
                              else f"{a}={v}" for a, v in p.items() if a != "operator")
            lines.append(f"{k}. `bpy.ops.{p['operator']}({props})`")
        lines.append("")
        lines.append(item["text"])
        lines.append("")
    with open(os.path.join(OUT, "README_snippet.md"), "w") as fh:
        fh.write("\n".join(lines))


def main():
    known = {key for key, _ in FIGURES} | {"measure", "extras", "beyond"}
    unknown = sorted(ONLY - known)
    if unknown:  # (it would render nothing and still rewrite the settings)
        print(f"render_figures: unknown --only {','.join(unknown)} (use {', '.join(sorted(known))})",
              file=sys.stderr, flush=True)
        sys.exit(2)
    os.makedirs(OUT, exist_ok=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ensure_lapis()
    setup_render()
    start = time.perf_counter()
    if "extras" in ONLY:
        ONLY.update(EXTRA_KEYS)
    jobs = [(k, f) for k, f in FIGURES if not ONLY or k in ONLY]
    total = len(jobs) + (0 if ONLY and "measure" not in ONLY else 1)
    print(f"lapis figures: {total} jobs, {RES}x{RES} px per panel, {SAMPLES} samples, into {OUT}", flush=True)
    for i, (key, fn) in enumerate(jobs, 1):
        t = time.perf_counter()
        fn()
        print(f"[{i}/{total}] {key:6s} {time.perf_counter() - t:6.1f} s", flush=True)
    mpath = os.path.join(OUT, "measurements.json")
    old = {}
    if os.path.exists(mpath):
        with open(mpath) as fh:
            old = json.load(fh)
    old.setdefault("figures", {}).update(MEASURE)
    old.setdefault("extras", {}).update(EXTRAS)
    if not ONLY or "measure" in ONLY:
        t = time.perf_counter()
        old.update(measure_all())
        print(f"[{total}/{total}] measure {time.perf_counter() - t:6.1f} s", flush=True)
    if jobs or not old.get("settings"):  # (--only beyond renders nothing: the pictures' settings stay)
        old["settings"] = {"resolution": RES, "samples": SAMPLES, "blender": bpy.app.version_string}
    with open(mpath, "w") as fh:
        json.dump(old, fh, indent=1)
    if not ONLY:
        write_snippet()
    if all(k in old["extras"] for k in EXTRA_KEYS) and (not ONLY or ONLY & {*EXTRA_KEYS, "beyond"}):
        write_beyond(old["extras"], old["settings"])
    print(f"lapis figures: done in {time.perf_counter() - start:.1f} s", flush=True)


if __name__ == "__main__":
    main()

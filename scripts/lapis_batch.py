"""Lapis headless batch: curvature, smoothing and enhancement pipelines on mesh files.

Runs as  blender --background --python scripts/lapis_batch.py -- ARGS
and as   python scripts/lapis_batch.py ARGS            (with the bpy module from PyPI)

Every step calls the same operator as the sidebar buttons (bpy.ops.mesh.lapis_*);
this script only reads files, selects the meshes, calls the operators in order,
and writes the results.  Run with --help for the step syntax and examples.
"""

import argparse
import contextlib
import os
import sys
import time

EXIT_OK = 0
EXIT_FAILED = 1  # an input could not be read or processed, or an output could not be written
EXIT_USAGE = 2   # the command line is wrong: unknown option, step, parameter or value

INPUT_FORMATS = (".obj", ".ply", ".stl", ".blend")
OUTPUT_FORMATS = ("ply", "obj", "blend")
VALUE_FORMATS = ("npy", "csv")
#: FLOAT POINT attributes written by mesh.lapis_curvature, by kind (SPEC §3).
CURVATURE_ATTRIBUTES = {
    "UNIFORM_MEAN": "mean_curvature_uniform",
    "MEAN": "mean_curvature",
    "GAUSSIAN": "gaussian_curvature",
}

EPILOG = """\
steps (applied in the order given; each --step calls one Lapis operator):
  curvature[:KIND][,key=value...]   mesh.lapis_curvature
      kind        uniform | mean | gaussian     (default mean; also UNIFORM_MEAN, MEAN, GAUSSIAN)
                  uniform -> attribute mean_curvature_uniform, mean -> mean_curvature
                  (Laplace-Beltrami), gaussian -> gaussian_curvature
      area        barycentric | voronoi         (default barycentric)
      signed      0 | 1                         (mean only; default 0)
      range_mode  percentile | manual           colour range (default percentile)
      percentile  0..49                         percent clamped at each end (default 5)
      range_min, range_max                      colour range for range_mode=manual
  smooth[:METHOD][,key=value...]    mesh.lapis_smooth
      method      uniform | cotan               (default uniform; cotan = Laplace-Beltrami)
      iterations  0..100000                     (default 10)
      step        0..1                          lambda (default 0.5)
      vertex_group NAME                         weights scale the step (.blend inputs)
      invert_vertex_group 0 | 1                 use 1 - weight
  enhance[:METHOD][,key=value...]   mesh.lapis_enhance
      method      cotan | uniform               (default cotan)
      iterations  0..100000                     (default 10)
      alpha       0..1000                       (default 2.0)
      step        0..1                          (default 0.5)
      vertex_group, invert_vertex_group         as for smooth
  save:LABEL                        write the outputs of the mesh as it is now, as
                                    <name>.LABEL.* (e.g. before and after smoothing)
  reload                            read the input again (start over from the original)
  Names and values are case-insensitive; a bare value sets the kind, method or label.
  Smooth and enhance steps remove curvature attributes computed before them (they
  would no longer describe the moved mesh): compute curvature after, or save before.

outputs:
  --out DIR writes DIR/<input name>.<format> for each --format at the end of the
  pipeline (unless its last step is a save step), and DIR/<input name>.LABEL.*
  at each save:LABEL step.  A .blend input contributes every mesh object of its
  active view layer (hidden ones are unhidden); when it holds several, each gets
  its own PLY and value files, <name>.<object>.*.  --values npy writes <name>.<attribute>.npy (float32, one
  value per vertex) and <name>.positions.npy (n x 3); --values csv writes
  <name>.csv with columns vertex,x,y,z,<curvature attributes>.  --out FILE.ply,
  FILE.obj or FILE.blend names the output file itself (one input only).
  PLY files carry each curvature as a float vertex property and the last colour
  map as red/green/blue/alpha; OBJ files carry the colour map as vertex colours.
  Positions are in Blender's world coordinates, as its exporters write them (an
  OBJ is Y-up, so Blender turns it Z-up; its OBJ exporter turns it back).
  Vertices without a curvature value (boundary, non-manifold) hold 0.0.
  Outputs are written to temporary files and renamed into place only when every
  input and step succeeded: a failed run writes nothing.

exit codes:
  0  success
  1  an input is missing, unreadable or has no mesh, an operator refused a mesh
     (for example empty, no faces, NaN coordinates), or an output failed
  2  usage error: unknown option, step, parameter or value

examples:
  # the three curvatures of the bunny, with values for numpy and a spreadsheet
  python scripts/lapis_batch.py data/bunny.obj --out out/curv --values npy,csv \\
      --step curvature:uniform --step curvature:mean --step curvature:gaussian

  # Figures 1-4 and 6 in one run: curvatures; smoothed; enhanced (from the original)
  python scripts/lapis_batch.py data/bunny.obj --out out/demo --values npy,csv \\
      --step curvature:uniform --step curvature:mean --step curvature:gaussian \\
      --step save:curvature \\
      --step smooth:uniform,iterations=10 --step curvature:mean --step save:smoothed \\
      --step reload --step enhance:cotan,iterations=10,alpha=2 --step curvature:mean \\
      --step save:enhanced

  # Figure 7: enhance, smooth 3x uniform, enhance, then the mean curvature
  python scripts/lapis_batch.py data/max_nice.obj --out out/fig7 --format ply,blend \\
      --step enhance --step smooth:uniform,iterations=3 --step enhance --step curvature:mean

  # Figure 5: 10 Laplace-Beltrami iterations on the open face scan, written as one OBJ
  python scripts/lapis_batch.py data/face_scan_neutral.ply --out out/face_smooth.obj \\
      --step smooth:cotan,iterations=10

  # inside Blender
  blender --background --python scripts/lapis_batch.py -- scene.blend --out out/ \\
      --format blend --step curvature:kind=mean,area=voronoi,signed=1
"""


class BatchError(Exception):
    """A failure reported as one line on stderr; ``code`` is the exit code."""

    def __init__(self, message, code=EXIT_FAILED):
        super().__init__(message)
        self.code = code


# --------------------------------------------------------------------------- step syntax

def _enum(*choices, aliases=None):
    table = {c.lower(): c for c in choices}
    table.update(aliases or {})

    def convert(text):
        key = text.strip().lower().replace("-", "_")
        if key not in table:
            raise ValueError(f"one of {', '.join(c.lower() for c in choices)}")
        return table[key]

    convert.choices = table
    return convert


def _number(kind, low=None, high=None):
    def convert(text):
        try:
            value = kind(text)
        except ValueError:
            raise ValueError("an integer" if kind is int else "a number") from None
        if value != value or (low is not None and value < low) or (high is not None and value > high):
            raise ValueError(f"a number from {low} to {high}" if high is not None else f"at least {low}")
        return value

    return convert


def _bool(text):
    key = text.strip().lower()
    if key in ("1", "true", "yes", "on"):
        return True
    if key in ("0", "false", "no", "off"):
        return False
    raise ValueError("0 or 1")


def _name(text):
    text = text.strip()
    if not text:
        raise ValueError("a name")
    return text


def _label(text):
    text = text.strip()
    if not text or not all(c.isalnum() or c in "-_" for c in text):
        raise ValueError("letters, digits, '-' or '_'")
    return text


_KIND = _enum("UNIFORM_MEAN", "MEAN", "GAUSSIAN", aliases={
    "uniform": "UNIFORM_MEAN", "laplace_beltrami": "MEAN", "lb": "MEAN", "cotan": "MEAN"})
_METHOD = _enum("UNIFORM", "COTAN", aliases={"laplace_beltrami": "COTAN", "lb": "COTAN"})
_ITERATIONS = _number(int, 0, 100000)
_STEP = _number(float, 0.0, 1.0)

#: step name -> (operator name in bpy.ops.mesh, key of a bare value, {parameter: converter}).
STEPS = {
    "curvature": ("lapis_curvature", "kind", {
        "kind": _KIND,
        "area": _enum("BARYCENTRIC", "VORONOI", aliases={"mixed": "VORONOI"}),
        "signed": _bool,
        "range_mode": _enum("PERCENTILE", "MANUAL"),
        "percentile": _number(float, 0.0, 49.0),
        "range_min": _number(float),
        "range_max": _number(float),
    }),
    "smooth": ("lapis_smooth", "method", {
        "method": _METHOD, "iterations": _ITERATIONS, "step": _STEP,
        "vertex_group": _name, "invert_vertex_group": _bool}),
    "enhance": ("lapis_enhance", "method", {
        "method": _METHOD, "iterations": _ITERATIONS, "alpha": _number(float, 0.0, 1000.0), "step": _STEP,
        "vertex_group": _name, "invert_vertex_group": _bool}),
    # Not operators: bookkeeping steps of the pipeline itself.
    "save": (None, "label", {"label": _label}),
    "reload": (None, None, {}),
}
#: Defaults shown in progress lines (the operators' own defaults, SPEC §1).
STEP_DEFAULTS = {
    "curvature": {"kind": "MEAN", "area": "BARYCENTRIC"},
    "smooth": {"method": "UNIFORM", "iterations": 10, "step": 0.5},
    "enhance": {"method": "COTAN", "iterations": 10, "alpha": 2.0},
    "save": {},
    "reload": {},
}


class Step:
    """One pipeline step: an operator and the properties it is called with."""

    def __init__(self, name, params):
        self.name = name
        self.operator = STEPS[name][0]
        self.params = params

    def describe(self):
        shown = dict(STEP_DEFAULTS[self.name], **self.params)
        if self.name == "curvature" and shown["kind"] == "UNIFORM_MEAN":
            shown.pop("area")
        return " ".join([self.name] + [f"{k}={_show(v)}" for k, v in shown.items()])

    def __repr__(self):
        return f"Step({self.name!r}, {self.params!r})"


def _show(value):
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def parse_step(text):
    """``"smooth:uniform,iterations=3"`` -> ``Step('smooth', {'method': 'UNIFORM', 'iterations': 3})``.

    Raises ValueError with a message for the user.
    """
    name, _, rest = text.strip().partition(":")
    name = name.strip().lower()
    if name not in STEPS:
        raise ValueError(f"unknown step '{name}' (steps: {', '.join(STEPS)})")
    _, bare_key, spec = STEPS[name]
    params = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip().lower().replace("-", "_")
        if not eq and bare_key:
            key, value = bare_key, item
        if key not in spec:
            raise ValueError(f"unknown parameter '{key}' for step '{name}' "
                             f"(parameters: {', '.join(spec)})")
        if key in params:
            raise ValueError(f"parameter '{key}' given twice in '{text}'")
        try:
            params[key] = spec[key](value)
        except ValueError as error:
            raise ValueError(f"{name}: {key}={value.strip()!r} should be {error}") from None
    if name == "save" and "label" not in params:
        raise ValueError("save needs a label, e.g. save:smoothed (it names the files <input>.<label>.*)")
    return Step(name, params)


def _csv_choices(allowed, what):
    def convert(text):
        items = [t.strip().lower().lstrip(".") for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in allowed]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"unknown {what} '{','.join(bad) or text}' "
                                             f"(choose from {', '.join(allowed)})")
        return items

    return convert


def _step_arg(text):
    try:
        return parse_step(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        for action in self._actions:  # "argument -s/--step: ..." -> "--step: ..."
            if action.option_strings:
                message = message.replace(f"argument {'/'.join(action.option_strings)}:",
                                          f"{action.option_strings[-1]}:")
        raise BatchError(f"{message} (see --help)", EXIT_USAGE)


def build_parser():
    parser = _Parser(
        prog="lapis_batch.py",
        description="Apply Lapis curvature, smoothing and enhancement steps to mesh files "
                    "(OBJ, PLY, STL, .blend) and write PLY, OBJ or .blend, with the per-vertex "
                    "values as .npy/.csv on request.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh files: .obj .ply .stl .blend")
    parser.add_argument("-s", "--step", dest="steps", action="append", type=_step_arg, default=[],
                        metavar="STEP", help="a pipeline step, e.g. smooth:uniform,iterations=3 (repeatable)")
    parser.add_argument("-o", "--out", default="out", metavar="PATH",
                        help="output folder (default: ./out), or an output file .ply/.obj/.blend")
    parser.add_argument("-f", "--format", dest="formats", action="append",
                        type=_csv_choices(OUTPUT_FORMATS, "format"), metavar="FMT[,FMT]",
                        help="mesh output formats: ply, obj, blend (default: ply)")
    parser.add_argument("--values", action="append", type=_csv_choices(VALUE_FORMATS, "value format"),
                        default=[], metavar="FMT[,FMT]",
                        help="also write the per-vertex values: npy, csv")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    return parser


class Plan:
    """The parsed command line: what to read, what to do, what to write where."""

    def __init__(self, inputs, steps, out_dir, out_file, formats, values, quiet):
        self.inputs = inputs
        self.steps = steps
        self.out_dir = out_dir
        self.out_file = out_file  # explicit output file name, or None
        self.formats = formats
        self.values = values
        self.quiet = quiet

    def base_name(self, path):
        if self.out_file:
            return os.path.splitext(os.path.basename(self.out_file))[0]
        return os.path.splitext(os.path.basename(path))[0]


def _flatten(lists):
    seen = []
    for items in lists:
        for item in items:
            if item not in seen:
                seen.append(item)
    return seen


def parse_args(argv):
    """Command line -> :class:`Plan`. Raises BatchError(code=2) on usage errors."""
    args = build_parser().parse_args(argv)
    formats = _flatten(args.formats or [])
    values = _flatten(args.values)
    out = args.out
    out_ext = os.path.splitext(out)[1].lower().lstrip(".")
    out_file = None
    if out_ext in OUTPUT_FORMATS:
        if len(args.inputs) > 1:
            raise BatchError(f"--out {out} names one file but there are {len(args.inputs)} inputs: "
                             "give a folder", EXIT_USAGE)
        if formats and formats != [out_ext]:
            raise BatchError(f"--out {out} is a .{out_ext} file but --format asks for {','.join(formats)}",
                             EXIT_USAGE)
        out_file, formats = out, [out_ext]
        out_dir = os.path.dirname(out) or "."
    elif out_ext in INPUT_FORMATS or out_ext in ("stl", "npy", "csv"):
        raise BatchError(f"--out {out}: cannot write .{out_ext} (use a folder, .ply, .obj or .blend)",
                         EXIT_USAGE)
    else:
        out_dir = out
    plan = Plan(args.inputs, args.steps, out_dir, out_file, formats or ["ply"], values, args.quiet)
    labels = [step.params["label"] for step in plan.steps if step.name == "save"]
    twice = sorted({label for label in labels if labels.count(label) > 1})
    if twice:
        raise BatchError(f"save label '{twice[0]}' used twice", EXIT_USAGE)
    stems = {}
    for path in plan.inputs:
        stem = plan.base_name(path)
        if stem in stems:
            raise BatchError(f"inputs {stems[stem]} and {path} would both write '{stem}.*' to {out_dir}",
                             EXIT_USAGE)
        stems[stem] = path
    return plan


def check_inputs(paths):
    """Fail before any work when an input is missing, not a file, unreadable or of an unknown format."""
    for path in paths:
        ext = os.path.splitext(path)[1].lower()
        if not os.path.exists(path):
            raise BatchError(f"{path}: no such file")
        if not os.path.isfile(path):
            raise BatchError(f"{path}: not a file")
        if ext not in INPUT_FORMATS:
            raise BatchError(f"{path}: unsupported format '{ext}' (use {', '.join(INPUT_FORMATS)})")
        try:
            with open(path, "rb") as handle:
                handle.read(1)
        except OSError as error:
            raise BatchError(f"{path}: cannot read: {error.strerror or error}") from None


# --------------------------------------------------------------------------- Blender side

def _blender_message(error):
    """``RuntimeError("Error: why\\n")`` from an operator -> ``"why"``."""
    text = str(error).strip()
    for prefix in ("Error: ", "Warning: "):
        if text.startswith(prefix):
            text = text[len(prefix):]
    return " ".join(text.split("\n")[0].split()) or type(error).__name__


@contextlib.contextmanager
def _blender_log_to_stdout():
    """Send what Blender's C code writes to stderr meanwhile to stdout instead, so that stderr
    holds only this script's one-line error message (the importers log their errors there too)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        os.dup2(1, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


class Session:
    """Blender work for one run: load, run steps, write. Imports bpy only when created."""

    def __init__(self, plan, log):
        import bpy  # fails early, with a clear message, when bpy is missing
        from _lapis import ensure_lapis

        # Registered by this run (not by an installed extension): unregistered again in close().
        self.registered_here = not hasattr(bpy.types, "MESH_OT_lapis_curvature")
        ensure_lapis()
        self.bpy = bpy
        self.ensure_lapis = ensure_lapis
        self.plan = plan
        self.log = log

    def close(self):
        """Unregister what this run registered: the bpy 4.2 module crashes (SIGSEGV) at exit
        while Python operator classes are still registered."""
        if self.registered_here and "addon" in sys.modules:
            sys.modules["addon"].unregister()
            self.registered_here = False

    # ---- reading
    def load(self, path):
        """Replace the scene by ``path``'s content; return its mesh objects (selected, first active)."""
        bpy = self.bpy
        ext = os.path.splitext(path)[1].lower()
        try:
            with _blender_log_to_stdout():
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
        for obj in context.view_layer.objects:
            obj.select_set(False)
        for obj in objects:
            obj.hide_viewport = False
            obj.hide_set(False)
            obj.select_set(True)
        context.view_layer.objects.active = objects[0]
        return objects

    # ---- steps
    def drop_stale(self, objects):
        """Remove curvature attributes (and their colours) that no longer describe the moved mesh."""
        dropped = set()
        for mesh in {o.data for o in objects}:
            for name in CURVATURE_ATTRIBUTES.values():
                for attr_name in (name, name + "_color"):
                    attr = mesh.attributes.get(attr_name)  # by name: 4.2 references go stale
                    if attr is not None:
                        mesh.attributes.remove(attr)
                        if attr_name == name:
                            dropped.add(name)
        return sorted(dropped)

    def run_step(self, index, step, path, objects):
        op = getattr(self.bpy.ops.mesh, step.operator)
        start = time.perf_counter()
        try:
            result = op(**step.params)
        except RuntimeError as error:
            raise BatchError(f"{path}: step {index} ({step.describe()}) failed: {_blender_message(error)}") \
                from None
        if "FINISHED" not in result:
            raise BatchError(f"{path}: step {index} ({step.describe()}) did not finish: {sorted(result)}")
        seconds = time.perf_counter() - start
        n = sum(len(o.data.vertices) for o in {o.data: o for o in objects}.values())
        detail = f"{n:,} vertices"
        if step.name == "curvature":
            name = CURVATURE_ATTRIBUTES[step.params.get("kind", "MEAN")]
            import numpy as np

            values = np.concatenate([point_values(o.data, name) for o in objects])
            detail += f", {name} {values.min():.4g} to {values.max():.4g}"
        return seconds, detail

    # ---- writing
    def outputs(self, path, objects, label=None):
        """``[(final path, writer(temp path))]`` for one input, named ``<stem>[.<label>].*``."""
        plan = self.plan
        stem = plan.base_name(path) + (f".{label}" if label else "")
        folder = plan.out_dir
        items = []
        if plan.out_file and label:
            ext = os.path.splitext(plan.out_file)[1]
            items.append((os.path.join(folder, stem + ext),
                          lambda tmp, f=plan.formats[0]: self.write_mesh(f, tmp, objects)))
        elif plan.out_file:
            fmt = plan.formats[0]
            items.append((plan.out_file, lambda tmp, f=fmt: self.write_mesh(f, tmp, objects)))
        for fmt in ([] if plan.out_file else plan.formats):
            if fmt == "ply" and len(objects) > 1:
                for obj in objects:
                    items.append((os.path.join(folder, f"{stem}.{_safe(obj.name)}.ply"),
                                  lambda tmp, o=obj: self.write_mesh("ply", tmp, [o])))
            else:
                items.append((os.path.join(folder, f"{stem}.{fmt}"),
                              lambda tmp, f=fmt: self.write_mesh(f, tmp, objects)))
        if plan.values:
            for obj in objects:
                base = stem if len(objects) == 1 else f"{stem}.{_safe(obj.name)}"
                columns = self.value_columns(obj)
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

    def value_columns(self, obj):
        import numpy as np

        mesh = obj.data
        n = len(mesh.vertices)
        co = np.empty(3 * n, dtype=np.float32)
        mesh.vertices.foreach_get("co", co)
        matrix = np.array(obj.matrix_world, dtype=np.float64)
        world = co.reshape(n, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
        values = {name: point_values(mesh, name) for name in CURVATURE_ATTRIBUTES.values()
                  if _is_point_float(mesh, name)}
        return {"positions": world.astype(np.float32), "values": values}

    def write_mesh(self, fmt, tmp, objects):
        bpy = self.bpy
        view_layer = bpy.context.view_layer
        selected = [o for o in view_layer.objects if o.select_get()]
        for obj in selected:
            obj.select_set(False)
        for obj in objects:
            obj.select_set(True)
        try:
            with _blender_log_to_stdout():
                self._export(fmt, tmp, objects)
        except RuntimeError as error:
            raise BatchError(f"cannot write {fmt.upper()}: {_blender_message(error)}") from None
        finally:
            for obj in objects:
                obj.select_set(False)
            for obj in selected:
                obj.select_set(True)

    def _export(self, fmt, tmp, objects):
        """Blender's exporter for ``fmt``, on the selected ``objects``, without modifiers."""
        ops = self.bpy.ops.wm
        if fmt == "ply":
            ops.ply_export(filepath=tmp, export_selected_objects=True, apply_modifiers=False,
                           export_uv=False, export_normals=False, export_attributes=True,
                           export_colors="SRGB", export_triangulated_mesh=False)
            _check_ply(tmp, objects)
        elif fmt == "obj":
            ops.obj_export(filepath=tmp, export_selected_objects=True, apply_modifiers=False,
                           export_colors=True, export_materials=False)
        elif fmt == "blend":
            ops.save_as_mainfile(filepath=tmp, copy=True, check_existing=False)


def point_values(mesh, name):
    import numpy as np

    attr = mesh.attributes[name]
    values = np.empty(len(attr.data), dtype=np.float32)
    attr.data.foreach_get("value", values)
    return values


def _is_point_float(mesh, name):
    attr = mesh.attributes.get(name)
    return attr is not None and attr.data_type == "FLOAT" and attr.domain == "POINT"


def _safe(name):
    """An object name usable in a file name."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "object"


def _save_npy(tmp, array):
    import numpy as np

    with open(tmp, "wb") as handle:
        np.save(handle, array)


def _save_csv(tmp, columns):
    import numpy as np

    positions, values = columns["positions"], columns["values"]
    n = len(positions)
    table = np.column_stack([np.arange(n)] + [positions] + [values[k] for k in values]) if n else \
        np.empty((0, 4 + len(values)))
    header = ",".join(["vertex", "x", "y", "z", *values])
    np.savetxt(tmp, table, delimiter=",", header=header, comments="",
               fmt=["%d"] + ["%.9g"] * (3 + len(values)))


def _check_ply(tmp, objects):
    """Blender's PLY exporter must have written every curvature attribute as a vertex property."""
    with open(tmp, "rb") as handle:
        head = handle.read(4096).split(b"end_header")[0].decode("ascii", "replace")
    wanted = {name for o in objects for name in CURVATURE_ATTRIBUTES.values() if _is_point_float(o.data, name)}
    written = {line.split()[-1] for line in head.splitlines() if line.startswith("property ")}
    missing = sorted(wanted - written)
    if missing:
        raise BatchError(f"Blender's PLY exporter did not write {', '.join(missing)}")


# --------------------------------------------------------------------------- main

def run(plan):
    log = (lambda line: None) if plan.quiet else (lambda line: print(line, flush=True))
    check_inputs(plan.inputs)
    try:
        session = Session(plan, log)
    except ImportError as error:
        raise BatchError(f"cannot import Blender's Python API ({error}): run inside Blender "
                         "(blender --background --python ...) or install the bpy module") from None
    total = time.perf_counter()
    outputs = Outputs()
    try:
        for path in plan.inputs:
            run_input(session, plan, path, outputs, log)
        written = outputs.commit(log)
    finally:
        outputs.discard()
        session.close()
    log(f"lapis: {len(written)} file{'s' if len(written) != 1 else ''} written in "
        f"{time.perf_counter() - total:.2f} s")
    print(f"Outputs in {os.path.abspath(plan.out_dir)}", flush=True)
    return EXIT_OK


def run_input(session, plan, path, outputs, log):
    """Read one input, run every step on it, and stage its outputs."""
    start = time.perf_counter()
    objects = session.load(path)
    n = sum(len(o.data.vertices) for o in objects)
    log(f"lapis: {path}: {len(objects)} mesh object{'s' if len(objects) != 1 else ''}, "
        f"{n:,} vertices, read in {time.perf_counter() - start:.2f} s")
    for index, step in enumerate(plan.steps, 1):
        head = f"[{index}/{len(plan.steps)}] {step.describe()}"
        start = time.perf_counter()
        if step.name == "save":
            staged = outputs.stage(session.outputs(path, objects, step.params["label"]))
            log(f"{head}: {time.perf_counter() - start:.2f} s ({staged} file{'s' if staged != 1 else ''})")
            continue
        if step.name == "reload":
            objects = session.load(path)
            log(f"{head}: {time.perf_counter() - start:.2f} s ({path} read again)")
            continue
        if step.name != "curvature":
            dropped = session.drop_stale(objects)
        seconds, detail = session.run_step(index, step, path, objects)
        log(f"{head}: {seconds:.2f} s ({detail})")
        if step.name != "curvature" and dropped:
            log(f"  note: removed {', '.join(dropped)}: step {index} moves the vertices, so the values "
                "would be stale (compute curvature after it, or add a save step before it)")
    if not plan.steps or plan.steps[-1].name != "save":
        outputs.stage(session.outputs(path, objects))


class Outputs:
    """Outputs of the whole run: written as temporary files next to their targets (``stage``),
    renamed into place together at the end (``commit``), or removed (``discard``).

    A failing run leaves no output file, partial or complete, and no temporary file.
    """

    def __init__(self):
        self.staged = []   # (final path, temporary path)
        self.created = []  # folders this run made, deepest first

    def stage(self, items):
        for final, writer in items:
            folder, name = os.path.split(os.path.abspath(final))
            if any(os.path.abspath(done) == os.path.abspath(final) for done, _ in self.staged):
                raise BatchError(f"two outputs would be written to {final}", EXIT_USAGE)
            self._make_folder(folder)
            stem, ext = os.path.splitext(name)
            tmp = os.path.join(folder, f".{stem}.lapis-tmp-{os.getpid()}-{len(self.staged)}{ext}")
            self.staged.append((final, tmp))
            try:
                writer(tmp)
            except OSError as error:
                raise BatchError(f"cannot write {final}: {error.strerror or error}") from None
            if not os.path.isfile(tmp):
                raise BatchError(f"cannot write {final}: the exporter wrote nothing")
        return len(items)

    def commit(self, log):
        written = []
        for final, tmp in self.staged:
            os.replace(tmp, final)
            written.append(final)
            log(f"  wrote {final}")
        self.staged, self.created = [], []
        return written

    def discard(self):
        for _, tmp in self.staged:
            if os.path.exists(tmp):
                os.remove(tmp)
        for folder in self.created:
            try:
                os.rmdir(folder)  # only if still empty
            except OSError:
                pass
        self.staged, self.created = [], []

    def _make_folder(self, folder):
        missing = []
        while not os.path.isdir(folder):
            missing.append(folder)
            folder = os.path.dirname(folder)
        path = folder
        try:
            for path in reversed(missing):
                os.mkdir(path)
                self.created.insert(0, path)
        except OSError as error:
            raise BatchError(f"cannot create folder {path}: {error.strerror or error}") from None


def main(argv=None):
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    if argv is None:
        from _lapis import script_args

        argv = script_args()
    try:
        return run(parse_args(argv))
    except SystemExit as done:  # --help
        return done.code if isinstance(done.code, int) else EXIT_OK
    except BatchError as error:
        print(f"lapis_batch: error: {error}", file=sys.stderr, flush=True)
        return error.code
    except KeyboardInterrupt:
        print("lapis_batch: interrupted", file=sys.stderr, flush=True)
        return 130
    except Exception as error:  # a bug: still one line, unless asked for the traceback
        if os.environ.get("LAPIS_DEBUG"):
            raise
        print(f"lapis_batch: internal error: {type(error).__name__}: {error} "
              "(set LAPIS_DEBUG=1 for the traceback)", file=sys.stderr, flush=True)
        return EXIT_FAILED


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if code:
        sys.exit(code)

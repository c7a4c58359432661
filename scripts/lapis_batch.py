"""Lapis headless batch: curvature, smoothing and enhancement pipelines on mesh files.

Runs as  blender --background --python scripts/lapis_batch.py -- ARGS
and as   python scripts/lapis_batch.py ARGS            (with the bpy module from PyPI)

Every step calls the same operator as the sidebar buttons (bpy.ops.mesh.lapis_*);
this script only reads files, selects the meshes, calls the operators in order,
and writes the results.  Many inputs (files, folders, glob patterns) can run in
parallel worker processes (--jobs N).  Run with --help for the step syntax and examples.
"""

import argparse
import contextlib
import glob
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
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
#: FLOAT POINT attributes written by mesh.lapis_principal_curvatures (all four, every time).
PRINCIPAL_ATTRIBUTES = ("principal_curvature_max", "principal_curvature_min", "shape_index", "curvedness")
#: Every per-vertex value the batch exports (PLY properties, .npy files, CSV columns), in CSV order.
VALUE_ATTRIBUTES = tuple(CURVATURE_ATTRIBUTES.values()) + PRINCIPAL_ATTRIBUTES
#: Steps that only measure: they leave the vertices (and so earlier values) in place.
MEASURING_STEPS = ("curvature", "principal")

EPILOG = """\
inputs:
  Files (.obj .ply .stl .blend), folders (their mesh files; with --recursive also
  those of every subfolder, skipping hidden ones) and glob patterns, expanded by
  the script itself (quote them: 'scans/*.ply', 'scans/**/*.obj'), before or after
  the options (a name that starts with "-": ./-x.obj, or after a "--" that follows
  the options; a "--" first is Blender's separator).  Files found in subfolders of
  a folder or glob keep their relative folder under --out (scans/a/x.obj ->
  OUT/a/x.ply).  A folder or glob leaves out the files in the output folder when
  that is below it (". -r" and ./out: an earlier run's outputs are not read back).  Two inputs that would write the same
  names, or an output that would overwrite an input (--out the inputs' own
  folder), are a usage error.  Names known only once a file is read (the
  <name>.<object>.* of an OBJ or .blend with several objects) are checked as its
  outputs are written: an input whose file another input of the run writes fails
  (exit 1, none of its files written; with --jobs the input that gets there first
  keeps it); nothing is overwritten.  An input that fails keeps none of its names:
  another input may write them.

steps (applied in the order given; each --step calls one Lapis operator):
  curvature[:KIND][,key=value...]   mesh.lapis_curvature
      kind        uniform | mean | gaussian     (default mean; also UNIFORM_MEAN, MEAN, GAUSSIAN)
                  uniform -> attribute mean_curvature_uniform, mean -> mean_curvature
                  (Laplace-Beltrami), gaussian -> gaussian_curvature
      area        barycentric | voronoi         (default barycentric)
      signed      0 | 1                         (kind mean only, refused with the others; default 0)
      range_mode  percentile | manual           colour range (default percentile)
      percentile  0..49                         percent clamped at each end (default 5)
      range_min, range_max                      colour range for range_mode=manual (min <= max;
                                                defaults 0 and 1: range_min=5 alone is refused)
      use_evaluated 0 | 1                       on the evaluated mesh, its modifiers and shape
                                                keys applied ("With Modifiers"; .blend inputs;
                                                the same vertices, their count and numbering);
                                                the PLY/OBJ and the positions
                                                in .npy/.csv are then the evaluated mesh too (a
                                                .blend keeps modifiers and keys as they are);
                                                values of both kinds in one output: a warning,
                                                the base mesh written
  principal[:DISPLAY][,key=value...] mesh.lapis_principal_curvatures
      writes principal_curvature_max, principal_curvature_min (k1 >= k2, signed),
      shape_index (-1 cup .. 0 saddle .. 1 cap) and curvedness, all four at once
      display     shape_index | curvedness | principal_curvature_max (max, k1)
                  | principal_curvature_min (min, k2)   the colour map (default shape_index)
      area        voronoi | barycentric         (default voronoi)
      range_mode, percentile, range_min, range_max, use_evaluated   as for curvature
  smooth[:METHOD][,key=value...]    mesh.lapis_smooth
      method      uniform | cotan | taubin | implicit
                                                (default uniform; cotan = Laplace-Beltrami;
                                                taubin = lambda|mu, no shrinkage; implicit =
                                                backward Euler Laplace-Beltrami)
      iterations  0..100000                     (default 10; implicit: steps)
      step        0..1                          lambda (default 0.5)
      clamp_weights 0 | 1                       cotan: negative cotan weights -> 0 (default 0)
      taubin_laplacian uniform | cotan          taubin: the Laplacian stepped along
      pass_band   0.001..0.99                   taubin: k_PB, mu = 1/(k_PB - 1/lambda) (0.1)
      time_step   > 0                           implicit: in squared mean edge lengths (1.0)
      preserve_volume 0 | 1                     implicit: keep the enclosed volume (0)
      vertex_group NAME                         weights scale the step (.blend inputs)
      invert_vertex_group 0 | 1                 use 1 - weight
  enhance[:METHOD][,key=value...]   mesh.lapis_enhance
      method      cotan | uniform               (default cotan)
      iterations  0..100000                     (default 10)
      alpha       0..1000                       (default 2.0)
      step        0..1                          (default 0.5)
      clamp_weights, vertex_group, invert_vertex_group   as for smooth
  enhance_repair[:METHOD][,key=value...]  (or repair)  mesh.lapis_enhance_repair
      The exercise's Figure 7 as one step: ROUNDS x (enhance, then uniform smoothing
      that repairs flipped triangles); a round that cannot be repaired is undone and
      the step stops there (Blender prints a warning).
      rounds      1..100                        (default 2)
      method, iterations, alpha, step, clamp_weights   the enhancement, as for enhance
      repair_iterations 0..1000                 uniform iterations per round (default 3)
      max_extra_repair  0..1000                 more single iterations while flipped (default 20)
      vertex_group, invert_vertex_group         as for smooth
  save:LABEL                        write the outputs of the mesh as it is now, as
                                    <name>.LABEL.* (e.g. before and after smoothing)
  reload                            read the input again (start over from the original)
  Names and values are case-insensitive; a bare value sets the kind, method, display
  or label.  Parameters and enum values this list does not know are looked up in
  the operator's own properties (so new operator options work as key=value).
  Smooth and enhance steps remove curvature attributes computed before them (they
  would no longer describe the moved mesh): compute curvature after, or save before.

outputs:
  --out DIR writes DIR/<input name>.<format> for each --format at the end of the
  pipeline (unless its last step is a save step), and DIR/<input name>.LABEL.*
  at each save:LABEL step.  A .blend input contributes every mesh object of its
  active view layer (hidden ones and those of hidden collections too, which .blend
  outputs keep hidden; excluded collections stay out; empty ones, without vertices,
  are skipped with a warning); when it holds several, each gets
  its own PLY and value files, <name>.<object>.* (objects whose names give the same file
  name are numbered: <name>.Ball_A.*, <name>.Ball_A-2.*).  --values npy writes <name>.<attribute>.npy (float32, one
  value per vertex) and <name>.positions.npy (n x 3); --values csv writes
  <name>.csv with columns vertex,x,y,z,<value attributes>.  --out FILE.ply,
  FILE.obj or FILE.blend names the output file itself (one input only).
  PLY files carry each curvature, principal curvature, shape index and curvedness
  as a float vertex property and the last colour map as red/green/blue/alpha; OBJ
  files carry the colour map as vertex colours.  PLY, .npy and .csv keep the float32
  positions exactly; an OBJ keeps 6 decimals of each coordinate (Blender's exporter
  has no precision option), so curvature recomputed from an OBJ output can differ
  from the values written beside it (by percent on a fine scan): feed PLY to the
  next stage.
  Positions are in Blender's world coordinates: an OBJ input is Y-up, so Blender
  turns it Z-up (x, y, z -> x, -z, y, exactly) and its PLY, .npy and .csv are Z-up;
  an OBJ output turns it back.  An OBJ output of any other input (PLY, STL, .blend)
  has that input's coordinates, unturned, as its .npy and .csv.  A .blend
  object's world scale (its own and its parents') is first applied to its mesh, so
  the values describe the shape written; location and rotation stay on the object,
  and its children (empties, curves, ...) keep their world transforms.  An animated
  scale (keyframes, drivers; its own or a parent's), an object with a constraint that
  can set a scale (Copy Scale, Child Of, Transformation, Limit Scale, Stretch To, ...,
  not muted: it would scale it again) and one whose scale another object's such
  constraint reads are left unapplied, with a warning (Track To, Copy Location and
  the like do not count).
  Vertices without a curvature value (boundary, non-manifold) hold 0.0.

all or nothing, or each input on its own:
  By default (one process, no --keep-going) the run is one transaction: it stops at
  the first failing input and writes nothing at all; outputs are written to
  temporary files and renamed into place only when every input and step succeeded.
  With --keep-going or --jobs N (N > 1) each input is independent: a failing input
  is reported and the others go on; each input's outputs are still all or nothing
  (a failed input leaves none of its files, not even temporary ones, also when its
  worker process crashes), and the inputs that succeeded keep theirs.  --jobs N
  runs up to N worker processes, each its own Blender (the same bpy module, or the
  same Blender binary run as blender --background --factory-startup), that take
  the next input as soon as they are done; --jobs 0 uses one per CPU (those this
  process may use) and is independent also when that is one; with several worker
  processes each progress line starts with its input's name ("scans/a.obj: [1/2] ...":
  the workers' lines interleave).  These runs end with
  a summary table: input, ok or FAILED, vertices, time, and the files written or
  the one-line error; each failure is also one line on stderr, which names the
  files an earlier run left in the output folder under the failed input's name
  (they are not removed).  Hidden temporary files (.NAME.lapis-tmp-TAG-PID-K.EXT,
  NAME cut short where the whole would be too long for the folder) of a run that
  was killed are removed by the next run on the same machine (and in the same
  container) that writes to their folder, and a killed --jobs run's folder in the
  temporary folder ($TMPDIR/lapis-batch-TAG-PID-*) by the next --jobs run.
  A closed stdout (| head) stops the progress lines, not the run.

exit codes:
  0  success (every input)
  1  an input is missing, unreadable or has no mesh, an operator refused a mesh
     (for example empty, no faces, NaN coordinates), or an output failed (also a
     PLY or OBJ that Blender's exporter left short, as on a full disk); with
     --keep-going / --jobs: at least one input failed (the others were written).
     Also an input whose output file another input of the run writes.
     OBJ, PLY and STL files are checked for NaN and infinite coordinates before
     Blender imports them (it would read them as 0)
  2  usage error: unknown option, step, parameter or value (nothing was done)
  143, 130  stopped by SIGTERM ("terminated") or Ctrl-C ("interrupted"): nothing of the
     unfinished work was written (with --keep-going / --jobs the finished inputs' files
     were). A signal that arrives while Blender starts, or while an input's outputs are
     renamed into place, takes effect once that is done: never half of them renamed.
  A run that succeeds with degraded results (an operator's warning: modifiers left
  out, bow-tie vertices, flipped triangles, a solver that stopped early; an importer
  that dropped faces, as one line with the count of its like; an OBJ's vertices that
  no face or edge uses, which Blender's OBJ importer drops: the outputs' rows are then
  not the file's vertex numbers, a PLY keeps them) exits 0 and
  prints each warning as a line "lapis_batch: warning: INPUT: ..." on stderr, also
  with --quiet: check stderr to catch them. Of an importer's warnings of one kind
  (a binary file named .obj: one per "line") the first 20 are shown, then their count;
  control characters in them are shown as "?".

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

  # Figure 7 as pictured: 3 x (enhance, then 2 uniform iterations), then the mean curvature
  python scripts/lapis_batch.py data/max_nice.obj --out out/fig7 --format ply,blend \\
      --step enhance --step smooth:uniform,iterations=2 --step enhance \\
      --step smooth:uniform,iterations=2 --step enhance --step smooth:uniform,iterations=2 \\
      --step curvature:mean
  # ... or as one step that also checks the repair, then the shape index
  python scripts/lapis_batch.py data/max_nice.obj --out out/fig7 \\
      --step repair:rounds=3,alpha=2,repair_iterations=2 --step principal:shape_index

  # Figure 5: 10 Laplace-Beltrami iterations on the open face scan, written as one OBJ
  python scripts/lapis_batch.py data/face_scan_neutral.ply --out out/face_smooth.obj \\
      --step smooth:cotan,iterations=10

  # a whole folder tree and a glob, 4 worker processes, a summary table at the end
  python scripts/lapis_batch.py scans/ 'more/*.ply' --recursive --jobs 4 \\
      --out out/scans --values csv --step smooth:cotan,iterations=5 --step principal

  # inside Blender
  blender --background --python scripts/lapis_batch.py -- scene.blend --out out/ \\
      --format blend --step curvature:kind=mean,area=voronoi,signed=1,use_evaluated=1
"""


class BatchError(Exception):
    """A failure reported as one line on stderr; ``code`` is the exit code."""

    def __init__(self, message, code=EXIT_FAILED):
        super().__init__(message)
        self.code = code


# --------------------------------------------------------------------------- step syntax

def _plural(n, word):
    """ "1 file", "2 files", "1,000 files"."""
    return f"{n:,} {word}{'' if n == 1 else 's'}"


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
_SMOOTH_METHOD = _enum("UNIFORM", "COTAN", "TAUBIN", "IMPLICIT",
                       aliases={"laplace_beltrami": "COTAN", "lb": "COTAN"})
_AREA = _enum("BARYCENTRIC", "VORONOI", aliases={"mixed": "VORONOI"})
_DISPLAY = _enum(*PRINCIPAL_ATTRIBUTES, aliases={
    "max": "principal_curvature_max", "k1": "principal_curvature_max",
    "min": "principal_curvature_min", "k2": "principal_curvature_min"})
_ITERATIONS = _number(int, 0, 100000)
_STEP = _number(float, 0.0, 1.0)
_ALPHA = _number(float, 0.0, 1000.0)
_COLOUR_RANGE = {
    "range_mode": _enum("PERCENTILE", "MANUAL"),
    "percentile": _number(float, 0.0, 49.0),
    "range_min": _number(float),
    "range_max": _number(float),
    "use_evaluated": _bool,
}
_VERTEX_GROUP = {"vertex_group": _name, "invert_vertex_group": _bool}

#: step name -> (operator name in bpy.ops.mesh, key of a bare value, {parameter: converter}).
#: The table knows the operators' options at the time of writing (with aliases); anything else
#: is looked up in the operator's RNA when Blender is loaded (:func:`resolve_steps`), so a new
#: enum item (e.g. a smoothing method) or property works as key=value without changing this table.
STEPS = {
    "curvature": ("lapis_curvature", "kind", {"kind": _KIND, "area": _AREA, "signed": _bool, **_COLOUR_RANGE}),
    "principal": ("lapis_principal_curvatures", "display", {"display": _DISPLAY, "area": _AREA,
                                                             **_COLOUR_RANGE}),
    "smooth": ("lapis_smooth", "method", {
        "method": _SMOOTH_METHOD, "iterations": _ITERATIONS, "step": _STEP, "clamp_weights": _bool,
        "taubin_laplacian": _METHOD, "pass_band": _number(float, 0.001, 0.99),
        "time_step": _number(float, 1e-6, 1e6), "preserve_volume": _bool, **_VERTEX_GROUP}),
    "enhance": ("lapis_enhance", "method", {
        "method": _METHOD, "iterations": _ITERATIONS, "alpha": _ALPHA, "step": _STEP, "clamp_weights": _bool,
        **_VERTEX_GROUP}),
    "enhance_repair": ("lapis_enhance_repair", "method", {
        "rounds": _number(int, 1, 100), "method": _METHOD, "iterations": _ITERATIONS, "alpha": _ALPHA,
        "step": _STEP, "clamp_weights": _bool, "repair_iterations": _number(int, 0, 1000),
        "max_extra_repair": _number(int, 0, 1000), **_VERTEX_GROUP}),
    # Not operators: bookkeeping steps of the pipeline itself.
    "save": (None, "label", {"label": _label}),
    "reload": (None, None, {}),
}
STEP_ALIASES = {"repair": "enhance_repair", "enhance_and_repair": "enhance_repair",
                "principal_curvatures": "principal"}
#: Defaults shown in progress lines (the operators' own defaults, SPEC §1).
STEP_DEFAULTS = {
    "curvature": {"kind": "MEAN", "area": "BARYCENTRIC"},
    "principal": {"display": "shape_index", "area": "VORONOI"},
    "smooth": {"method": "UNIFORM", "iterations": 10, "step": 0.5},
    "enhance": {"method": "COTAN", "iterations": 10, "alpha": 2.0},
    "enhance_repair": {"rounds": 2, "method": "COTAN", "iterations": 10, "alpha": 2.0, "repair_iterations": 3},
    "save": {},
    "reload": {},
}


class Step:
    """One pipeline step: an operator and the properties it is called with.

    ``deferred`` holds ``{key: text}`` the static table does not know (a new property or enum
    item of the operator, or a typo): :func:`resolve_steps` converts them from the operator's RNA.
    """

    def __init__(self, name, params, deferred=None):
        self.name = name
        self.operator = STEPS[name][0]
        self.params = params
        self.deferred = dict(deferred or {})

    @property
    def measures(self):
        """True for steps that leave the vertices where they are."""
        return self.name in MEASURING_STEPS

    def value_attribute(self):
        """The attribute a measuring step shows in its colour map."""
        if self.name == "curvature":
            return CURVATURE_ATTRIBUTES.get(self.params.get("kind", "MEAN"))
        if self.name == "principal":
            return self.params.get("display", "shape_index")
        return None

    def describe(self):
        shown = dict(STEP_DEFAULTS[self.name], **self.params)
        if self.name == "curvature" and shown["kind"] == "UNIFORM_MEAN":
            shown.pop("area")
        shown.update(self.deferred)
        return " ".join([self.name] + [f"{k}={_show(v)}" for k, v in shown.items()])

    def to_json(self):
        if self.deferred:
            raise AssertionError("resolve the step's parameters first")
        return {"name": self.name, "params": self.params}

    @classmethod
    def from_json(cls, data):
        return cls(data["name"], data["params"])

    def __repr__(self):
        return f"Step({self.name!r}, {self.params!r})" + (f" deferred {self.deferred!r}" if self.deferred else "")


def _show(value):
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def parse_step(text):
    """``"smooth:uniform,iterations=3"`` -> ``Step('smooth', {'method': 'UNIFORM', 'iterations': 3})``.

    Raises ValueError with a message for the user. Keys and enum values of an operator step that
    the static table does not know are kept in ``step.deferred`` for :func:`resolve_steps`.
    """
    # The name ends at the first ':' or ',': "enhance,alpha=2" is "enhance" with no METHOD, as the help writes it.
    text = text.strip()
    end = min((i for i in (text.find(":"), text.find(",")) if i >= 0), default=len(text))
    name, rest = text[:end], text[end + 1:]
    name = name.strip().lower().replace("-", "_")
    name = STEP_ALIASES.get(name, name)
    if name not in STEPS:
        raise ValueError(f"unknown step '{name}' (steps: {', '.join(STEPS)}; also "
                         f"{', '.join(STEP_ALIASES)})")
    operator, bare_key, spec = STEPS[name]
    params, deferred = {}, {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip().lower().replace("-", "_")
        if not eq and bare_key:
            key, value = bare_key, item
        if key in params or key in deferred:
            raise ValueError(f"parameter '{key}' given twice in '{text}'")
        if key not in spec:
            if operator is None:
                raise ValueError(f"unknown parameter '{key}' for step '{name}' "
                                 f"(parameters: {', '.join(spec) or 'none'})")
            deferred[key] = value.strip()
            continue
        convert = spec[key]
        if hasattr(convert, "choices") and value.strip().lower().replace("-", "_") not in convert.choices:
            deferred[key] = value.strip()  # perhaps an enum item added to the operator since
            continue
        try:
            params[key] = convert(value)
        except ValueError as error:
            raise ValueError(f"{name}: {key}={value.strip()!r} should be {error}") from None
    # (the operator would swap a reversed range, and ignore signed for other kinds, without a word)
    reversed_range = _reversed_range(name, params, RANGE_DEFAULTS)
    if reversed_range:
        raise ValueError(reversed_range)
    if name == "curvature" and params.get("signed") and params.get("kind", "MEAN") != "MEAN":
        raise ValueError(f"{name}: signed=1 is for kind=mean only (the Laplace-Beltrami mean curvature), "
                         f"not kind={params['kind'].lower()}")
    if name == "save" and "label" not in params:
        raise ValueError("save needs a label, e.g. save:smoothed (it names the files <input>.<label>.*)")
    return Step(name, params, deferred)


#: The operators' colour range defaults (properties.range_min_property, range_max_property), for
#: a range given by one end only; :func:`resolve_steps` checks again with the operator's RNA.
RANGE_DEFAULTS = {"range_min": 0.0, "range_max": 1.0}


def _reversed_range(name, params, defaults):
    """The message for a colour range whose low end is above its high end, or None. An end not
    given is the operator's default: range_min=5 alone is 5 to 1."""
    if "range_min" not in params and "range_max" not in params:
        return None
    low = params.get("range_min", defaults["range_min"])
    high = params.get("range_max", defaults["range_max"])
    if low <= high:
        return None
    shown = {key: _show(params[key]) if key in params else f"{_show(defaults[key])} (the default)"
             for key in ("range_min", "range_max")}
    return f"{name}: range_min={shown['range_min']} is above range_max={shown['range_max']}"


def _one_ended_range(step):
    """True for an operator step given one end of its colour range: the other is the operator's."""
    return bool(step.operator) and ("range_min" in step.params) != ("range_max" in step.params)


def operator_properties(bpy, operator):
    """``{identifier: bpy.types.Property}`` of ``bpy.ops.mesh.<operator>``."""
    rna = getattr(bpy.ops.mesh, operator).get_rna_type()
    return {p.identifier: p for p in rna.properties if p.identifier != "rna_type"}


def rna_converter(prop):
    """A converter like the static table's, from an operator property's RNA (type, items, hard range)."""
    if getattr(prop, "is_array", False) or getattr(prop, "array_length", 0):
        return None
    if prop.type == "ENUM":
        if prop.is_enum_flag:
            return None
        return _enum(*(item.identifier for item in prop.enum_items))
    if prop.type == "BOOLEAN":
        return _bool
    if prop.type in ("INT", "FLOAT"):
        kind = int if prop.type == "INT" else float
        low = prop.hard_min if abs(prop.hard_min) < 1e30 else None
        high = prop.hard_max if abs(prop.hard_max) < 1e30 else None
        return _number(kind, low, high)
    if prop.type == "STRING":
        return lambda text: text.strip()
    return None


def resolve_steps(steps, bpy):
    """Convert every step's ``deferred`` parameters with the operator's own RNA.

    Raises BatchError(code=2) for parameters or values the operator does not have either.
    """
    for step in steps:
        if _one_ended_range(step):
            props = operator_properties(bpy, step.operator)
            defaults = {key: props[key].default if key in props else value
                        for key, value in RANGE_DEFAULTS.items()}
            reversed_range = _reversed_range(step.name, step.params, defaults)
            if reversed_range:
                raise BatchError(f"--step: {reversed_range} (see --help)", EXIT_USAGE)
        if not step.deferred:
            continue
        props = operator_properties(bpy, step.operator)
        spec = STEPS[step.name][2]
        for key, text in list(step.deferred.items()):
            convert = rna_converter(props[key]) if key in props else None
            if convert is None:
                known = list(spec) + [k for k, p in props.items() if k not in spec and rna_converter(p)]
                raise BatchError(f"--step: unknown parameter '{key}' for step '{step.name}' "
                                 f"(parameters: {', '.join(known)}) (see --help)", EXIT_USAGE)
            static = spec.get(key)
            try:
                value = convert(text)
            except ValueError as error:
                message = str(error)
                if hasattr(convert, "choices"):  # the operator's items, and the table's aliases
                    extra = [a for a in getattr(static, "choices", {}) if a not in convert.choices]
                    message = "one of " + ", ".join(list(convert.choices) + extra)
                raise BatchError(f"--step: {step.name}: {key}={text!r} should be {message} (see --help)",
                                 EXIT_USAGE) from None
            step.params[key] = value
            del step.deferred[key]
    return steps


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


def _jobs_arg(text):
    """``--jobs N``, kept as given: 0 ("one per CPU") is resolved in :func:`parse_args`, after it
    has made the run independent whatever the count (see :func:`cpu_count`)."""
    try:
        jobs = int(text)
    except ValueError:
        jobs = -1
    if jobs < 0:
        raise argparse.ArgumentTypeError(f"'{text}' should be a number of processes (0: one per CPU)")
    return jobs


def cpu_count():
    """The CPUs this process may run on: its affinity mask (taskset, a container's cpuset) where
    the system has one, which can be fewer than the machine's (``os.cpu_count``)."""
    if hasattr(os, "process_cpu_count"):  # Python 3.13: the affinity mask, or PYTHON_CPU_COUNT
        return max(os.process_cpu_count() or 1, 1)
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # no affinity masks here (macOS, Windows)
        return max(os.cpu_count() or 1, 1)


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
                    "values as .npy/.csv on request. Many inputs can run in parallel (--jobs).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="mesh files (.obj .ply .stl .blend), folders or glob patterns")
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
    parser.add_argument("-r", "--recursive", action="store_true",
                        help="folder inputs: also the mesh files of their subfolders")
    parser.add_argument("-j", "--jobs", type=_jobs_arg, default=1, metavar="N",
                        help="worker processes, one Blender each (default 1; 0: one per CPU); "
                             "N > 1 implies --keep-going")
    parser.add_argument("-k", "--keep-going", action="store_true",
                        help="each input on its own: a failing input does not stop the others, and only "
                             "its own outputs are withheld (default: all inputs or nothing)")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress lines (warnings and errors still go to stderr)")
    parser.add_argument("--report", metavar="FILE.json",
                        help="also write what the run did as JSON: the exit code, the files written, "
                             "each input's status, vertices, seconds, outputs and error (and "
                             "dropped_vertices: an OBJ's vertices no face or edge used; every input is "
                             "listed, 'not run' or 'interrupted' if the run stopped first), and every "
                             "warning and error line (written whatever the outcome, usage errors "
                             "included; it must be a .json file, so that it cannot replace a mesh). "
                             "As the run starts, a stub with status 'running' and exit_code null "
                             "replaces an earlier report: a killed run (SIGKILL) leaves that, the "
                             "finished one has status 'finished'")
    return parser


class Input:
    """One mesh file to process: ``path`` as found, ``subdir`` its folder under --out, and
    ``problem``, the reason it cannot be processed (missing, unsupported, ...), or None."""

    __slots__ = ("path", "subdir", "problem")

    def __init__(self, path, subdir="", problem=None):
        self.path, self.subdir, self.problem = path, subdir, problem

    def __repr__(self):
        return f"Input({self.path!r}, {self.subdir!r}, {self.problem!r})"

    def __eq__(self, other):
        return isinstance(other, Input) and (self.path, self.subdir, self.problem) == \
            (other.path, other.subdir, other.problem)


def _is_mesh_file(path):
    return os.path.splitext(path)[1].lower() in INPUT_FORMATS and os.path.isfile(path)


def _folder_meshes(folder, recursive, skip=None, skipped=None):
    """Mesh files in ``folder`` (and its subfolders), sorted, hidden files and folders skipped,
    and those ``skip(path)`` is true for (added to the list ``skipped``)."""
    found = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for path in (os.path.join(root, f) for f in sorted(files) if not f.startswith(".")):
            if not _is_mesh_file(path):
                continue
            if skip is not None and skip(path):
                if skipped is not None:
                    skipped.append(path)
                continue
            found.append(path)
        if not recursive:
            break
    return found


def _is_below(path, folder):
    """True when the real path ``path`` is inside the real path ``folder`` (not ``folder`` itself)."""
    try:
        return path != folder and os.path.commonpath([path, folder]) == folder
    except ValueError:  # another drive (Windows)
        return False


def _output_folder_test(root, out_dir):
    """For a folder or glob pattern expanded from ``root``: a test true for the files inside the
    output folder when it is below ``root`` (``lapis_batch.py . -r`` and the default ./out): those
    are an earlier run's outputs, which a second run would read back as inputs (writing
    out/out/...). None when the output folder is ``root`` itself or elsewhere: writing beside the
    inputs is a choice, their files stay inputs, and an output that would overwrite one of them is
    refused (:func:`planned_mesh_outputs`)."""
    if out_dir is None:
        return None
    out, root = os.path.realpath(out_dir), os.path.realpath(root)
    if not _is_below(out, root):
        return None
    return lambda path: _is_below(os.path.realpath(path), out)


def _has_magic(text):
    return any(c in text for c in "*?[")


def _glob_base(pattern):
    """The leading folders of ``pattern`` without wildcards: 'scans/*/x.obj' -> 'scans'."""
    parts = pattern.replace(os.sep, "/").split("/")
    fixed = []
    for part in parts[:-1]:
        if _has_magic(part):
            break
        fixed.append(part)
    return "/".join(fixed) + ("/" if fixed == [""] else "") or "."


def _subdir(path, base):
    rel = os.path.dirname(os.path.relpath(path, base))
    return "" if rel in ("", ".") or rel.startswith("..") else rel


def expand_inputs(items, recursive=False, out_dir=None, skipped=None):
    """Command-line inputs -> [:class:`Input`]: files as given, folders and glob patterns expanded
    (the script's own expansion: no shell needed). Every problem it can see without Blender
    (missing, not a file, unsupported format, unreadable, no match, no mesh file) is recorded
    in ``Input.problem``; duplicates (the same file twice) are dropped. Folders and patterns
    leave out the files inside the output folder ``out_dir`` when it is below them (see
    :func:`_output_folder_test`); those go to the list ``skipped``."""
    expanded = []
    skipped = [] if skipped is None else skipped
    for item in items:
        if os.path.isdir(item):
            in_output = _output_folder_test(item, out_dir)
            before = len(skipped)
            found = _folder_meshes(item, recursive, in_output, skipped)
            if not found:
                hint = ""
                if len(skipped) > before:
                    hint = (f"; {len(skipped) - before} in the output folder {out_dir} were left out "
                            "(an earlier run's outputs): name them to read them")
                elif not recursive and _folder_meshes(item, True, in_output):
                    hint = "; its subfolders have some: add --recursive"
                expanded.append(Input(item, "", f"{item}: no mesh files ({' '.join(INPUT_FORMATS)}) in the "
                                                f"folder{' or its subfolders' if recursive else ''}{hint}"))
            expanded += [Input(path, _subdir(path, item)) for path in found]
        elif _has_magic(item) and not os.path.exists(item):
            matches = sorted(glob.glob(item, recursive=True))
            base = _glob_base(item)
            in_output = _output_folder_test(base, out_dir)
            before = len(skipped)
            found = []
            for match in matches:
                if os.path.isdir(match):
                    found += _folder_meshes(match, recursive, in_output, skipped)
                elif _is_mesh_file(match) and not os.path.basename(match).startswith("."):
                    if in_output is not None and in_output(match):
                        skipped.append(match)
                    else:
                        found.append(match)
            if not found:
                if len(skipped) > before:
                    others = (f" except {len(skipped) - before} in the output folder {out_dir} (an earlier run's "
                              "outputs): name them to read them")
                else:
                    others = f" ({len(matches)} other file{'s' if len(matches) != 1 else ''} do)" if matches else ""
                expanded.append(Input(item, "", f"{item}: no mesh file matches{others}"))
            expanded += [Input(path, _subdir(path, base)) for path in found]
        else:
            expanded.append(Input(item, "", _file_problem(item)))
    unique, seen = [], set()
    for inp in expanded:
        key = os.path.realpath(inp.path) if inp.problem is None else ("problem", inp.path, inp.problem)
        if key not in seen:
            seen.add(key)
            unique.append(inp)
    return unique


def _file_problem(path):
    """Why an explicitly named file cannot be an input, or None."""
    ext = os.path.splitext(path)[1].lower()
    if not os.path.exists(path):
        return f"{path}: no such file"
    if not os.path.isfile(path):
        return f"{path}: not a file"
    if ext not in INPUT_FORMATS:
        return f"{path}: unsupported format '{ext}' (use {', '.join(INPUT_FORMATS)})"
    try:
        with open(path, "rb") as handle:
            handle.read(1)
    except OSError as error:
        return f"{path}: cannot read: {error.strerror or error}"
    return None


class Plan:
    """The parsed command line: what to read, what to do, what to write where."""

    def __init__(self, inputs, steps, out_dir, out_file, formats, values, quiet, jobs=1, keep_going=False):
        self.inputs = inputs      # [Input]
        self.steps = steps
        self.out_dir = out_dir
        self.out_file = out_file  # explicit output file name, or None
        self.formats = formats
        self.values = values
        self.quiet = quiet
        self.jobs = jobs
        self.keep_going = keep_going
        self.skipped = []         # files of the output folder the expansion left out

    @property
    def independent(self):
        """Each input on its own (--keep-going or --jobs N > 1), else all inputs or nothing."""
        return self.keep_going or self.jobs > 1

    def base_name(self, path):
        if self.out_file:
            return os.path.splitext(os.path.basename(self.out_file))[0]
        return os.path.splitext(os.path.basename(path))[0]

    def folder(self, inp):
        """The output folder of an input."""
        return os.path.join(self.out_dir, inp.subdir) if inp.subdir else self.out_dir

    def to_json(self):
        return {"steps": [s.to_json() for s in self.steps], "out_dir": self.out_dir, "out_file": self.out_file,
                "formats": self.formats, "values": self.values, "quiet": self.quiet}

    @classmethod
    def from_json(cls, data):
        return cls([], [Step.from_json(s) for s in data["steps"]], data["out_dir"], data["out_file"],
                   data["formats"], data["values"], data["quiet"], keep_going=True)


def _flatten(lists):
    seen = []
    for items in lists:
        for item in items:
            if item not in seen:
                seen.append(item)
    return seen


def _parse_command_line(argv):
    """Options and inputs in any order ("--out o a.obj --step smooth b.obj"): argparse's
    parse_intermixed_args. Everything after "--" is an input, also a name starting with "-",
    which intermixed parsing would take for an option: it is parsed as "./-name" (the same file)
    and given its own name back."""
    argv, tail = list(argv), []
    if "--" in argv:
        cut = argv.index("--")
        argv, tail = argv[:cut], argv[cut + 1:]
    try:
        args = build_parser().parse_intermixed_args(
            argv + [os.path.join(".", item) if item.startswith("-") else item for item in tail])
    except BatchError as error:  # (a leading "--" is Blender's separator, dropped under plain Python too)
        dashed = [item for item in argv if item.startswith("-") and os.path.isfile(item)]
        if dashed:
            message = str(error).removesuffix(" (see --help)")
            raise BatchError(f"{message} ({dashed[0]} is a file: name it ./{dashed[0]}, or put it after a '--' "
                             "that follows the options; see --help)", error.code) from None
        raise
    if tail:  # the inputs keep the command line's order: those after "--" come last
        args.inputs[-len(tail):] = tail
    return args


def planned_mesh_outputs(plan, inp):
    """The mesh files the run would write for ``inp``, as far as they are known before reading it:
    <stem>.<label>.<fmt> at each save step and <stem>.<fmt> at the end (or the --out file).
    (A .blend input with several objects also writes <stem>.<object>.ply.)"""
    stem, folder = plan.base_name(inp.path), plan.folder(inp)
    labels = [step.params["label"] for step in plan.steps if step.name == "save"]
    at_end = not plan.steps or plan.steps[-1].name != "save"
    if plan.out_file:
        ext = os.path.splitext(plan.out_file)[1]
        return [os.path.join(folder, f"{stem}.{label}{ext}") for label in labels] + \
            ([plan.out_file] if at_end else [])
    stems = [f"{stem}.{label}" for label in labels] + ([stem] if at_end else [])
    return [os.path.join(folder, f"{name}.{fmt}") for name in stems for fmt in plan.formats]


def parse_args(argv):
    """Command line -> :class:`Plan`. Raises BatchError(code=2) on usage errors."""
    args = _parse_command_line(argv)
    formats = _flatten(args.formats or [])
    values = _flatten(args.values)
    out = args.out
    out_ext = os.path.splitext(out)[1].lower().lstrip(".")
    # Folders and patterns leave out an earlier run's outputs in the output folder (a folder only).
    skipped = []
    inputs = expand_inputs(args.inputs, args.recursive, None if out_ext in OUTPUT_FORMATS else out, skipped)
    out_file = None
    if out_ext in OUTPUT_FORMATS:
        if len(inputs) > 1:
            raise BatchError(f"--out {out} names one file but there are {len(inputs)} inputs: "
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
    # --jobs 0 is "one per CPU", and each input on its own like any --jobs other than 1, also on
    # a machine (or in a CPU set) of one CPU, where the count alone would say all or nothing.
    jobs = args.jobs or cpu_count()
    plan = Plan(inputs, args.steps, out_dir, out_file, formats or ["ply"], values, args.quiet,
                jobs, args.keep_going or args.jobs != 1)
    plan.skipped = skipped
    labels = [step.params["label"] for step in plan.steps if step.name == "save"]
    twice = sorted({label for label in labels if labels.count(label) > 1})
    if twice:
        raise BatchError(f"save label '{twice[0]}' used twice", EXIT_USAGE)
    stems, planned = {}, {}
    for inp in plan.inputs:
        if inp.problem:
            continue  # missing, unreadable, a pattern without files...: it writes nothing, and its
            # own problem is what to report, not a clash with an input of the same name
        stem = os.path.join(inp.subdir, plan.base_name(inp.path))
        if stem in stems:
            raise BatchError(f"inputs {stems[stem]} and {inp.path} would both write '{stem}.*' to {out_dir}",
                             EXIT_USAGE)
        stems[stem] = inp.path
        # Different stems can still meet: save:A of two.obj and the input two.A.stl both write two.A.ply.
        for output in planned_mesh_outputs(plan, inp):
            if output.endswith(".ply") and os.path.splitext(inp.path)[1].lower() in (".obj", ".blend"):
                continue  # one PLY per object if it holds several: the names are known once it is read
            other = planned.setdefault(os.path.normcase(os.path.abspath(output)), inp.path)
            if other != inp.path:
                raise BatchError(f"inputs {other} and {inp.path} would both write {output}", EXIT_USAGE)
    # An output written over an input would lose the original (e.g. --out the inputs' own folder).
    inputs_by_path = {os.path.realpath(inp.path): inp.path for inp in plan.inputs if not inp.problem}
    for inp in plan.inputs:
        for output in [] if inp.problem else planned_mesh_outputs(plan, inp):
            victim = inputs_by_path.get(os.path.realpath(output))
            if victim is not None:
                raise BatchError(f"--out {out} would overwrite the input {victim}"
                                 + (f" (with {output})" if output != victim else "")
                                 + f": give another --out {'file' if out_file else 'folder'}", EXIT_USAGE)
    return plan


def check_inputs(inputs):
    """All or nothing: fail before any work when an input is missing, not a file, unreadable,
    of an unknown format, or a folder or pattern without mesh files."""
    for inp in inputs:
        if inp.problem:
            raise BatchError(inp.problem)


# --------------------------------------------------------------------------- NaN and infinity in mesh files

#: Bytes one of which every non-finite number's text has: each spelling of NaN and infinity
#: ("nan", "inf", "Infinity", any case) an n, a value too large for float32 (1e39) an exponent.
_SUSPECT_BYTES = (b"n", b"N", b"e", b"E")
_SUSPECT = re.compile(rb"[nNeE]")
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def nonfinite_vertices(path, found=None):
    """How many vertices of the OBJ, PLY or STL file ``path`` have a NaN or infinite coordinate
    (or one too large for Blender's float32), or None when this reader cannot tell (a layout it
    does not know: the file is then imported unchecked, as before).

    Blender's importers read such coordinates as 0 (5.3 moves the whole vertex to the origin,
    4.2 zeroes the component), and the operators would then measure the corrupted mesh without
    a word; a .blend keeps them, and the operators refuse them. Reads only the coordinates,
    with numpy; at a million vertices (2 million triangles) on the test machine: binary PLY
    0.02 s, binary STL 0.15 s, ASCII PLY 0.15 s, OBJ 0.25 s (0.65 s written with exponents),
    ASCII STL (300 MB) 1.4 s, against 0.6-3 s for Blender's import. Text is parsed only where a
    number could be non-finite. ``found`` (a dict), for an OBJ: gets ``vertices``, the number of
    its vertex lines (Blender's importer drops the vertices no face or edge uses).
    """
    ext = os.path.splitext(path)[1].lower()
    reader = {".obj": _obj_nonfinite, ".ply": _ply_nonfinite, ".stl": _stl_nonfinite}.get(ext)
    if reader is None:
        return None
    try:
        with open(path, "rb") as handle:
            return reader(handle, found) if ext == ".obj" else reader(handle)
    except (OSError, ValueError, DeprecationWarning):  # unreadable or malformed: the importer says so
        return None


def _count_nonfinite(xyz, distinct=False):
    """Rows of ``xyz`` (n x 3) with a coordinate that is not finite in float32; ``distinct``:
    count equal rows once (STL repeats a vertex in each of its triangles, Blender welds them)."""
    import numpy as np

    with np.errstate(over="ignore"):  # a float64 1e39 is inf in float32, as Blender reads it
        xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    bad = xyz[~np.isfinite(xyz).all(axis=1)]
    if distinct and len(bad):
        return len(np.unique(bad.view(np.dtype((np.void, bad.itemsize * 3)))))
    return len(bad)


def _text_nonfinite(rows, distinct=False):
    """:func:`_count_nonfinite` of texts "x y z ..." (one per vertex); only the rows that could
    hold a non-finite number (:data:`_SUSPECT`) are parsed, usually none."""
    import numpy as np

    joined = b"\n".join(rows)
    if not any(byte in joined for byte in _SUSPECT_BYTES):
        return 0
    if joined.count(b"e") + joined.count(b"E") > len(rows):  # written with exponents ("%e"): parse all
        values = _numbers(joined)  # at once, in the usual case of exactly x, y, z on each row
        if values is not None and values.size == 3 * len(rows):
            return _count_nonfinite(values.reshape(-1, 3), distinct)
    suspects = [row.split()[:3] for row in rows if _SUSPECT.search(row)]
    if not suspects:
        return 0
    xyz = np.array(suspects, dtype=bytes)  # (a row of fewer numbers: ValueError, "cannot tell")
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError("not three coordinates per vertex")
    return _count_nonfinite(xyz.astype(np.float64), distinct)


def _mapped(handle):
    """The file as a read-only buffer (no copy in memory), or b"" when it is empty."""
    import mmap

    if os.fstat(handle.fileno()).st_size == 0:
        return b""
    return mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)


def _obj_nonfinite(handle, found=None):
    """OBJ: the "v x y z [w]" lines (not vn, vt, vp); their number goes into ``found``."""
    data = _mapped(handle)
    # A pattern that starts with a literal newline is searched fast; the first line on its own.
    rows = re.findall(rb"\nv[ \t]([^\n]*)", data)
    first = re.match(rb"v[ \t]([^\n]*)", data)
    rows = ([first.group(1)] if first else []) + rows
    if found is not None:
        found["vertices"] = len(rows)
    return _text_nonfinite(rows)


def _ply_nonfinite(handle):
    """PLY, ASCII or binary: the x, y, z properties of the vertex element. Binary files only when
    the elements before it (if any) have no list properties, whose size is not known in advance."""
    import numpy as np

    if handle.readline().strip() != b"ply":
        return None
    fmt, elements = None, []  # elements: [name, count, [(property, numpy type or None for a list)]]
    for line in iter(handle.readline, b""):
        words = line.decode("ascii", "replace").split()
        if words[:1] == ["format"] and len(words) > 1:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"] and elements and len(words) >= 3:
            elements[-1][2].append((words[-1], None if words[1] == "list" else _PLY_TYPES.get(words[1])))
        elif words[:1] == ["end_header"]:
            break
    else:
        return None
    names = [element[0] for element in elements]
    if "vertex" not in names:
        return None
    k = names.index("vertex")
    count, properties = elements[k][1], elements[k][2]
    columns = [name for name, _ in properties]
    if any(kind is None for _, kind in properties) or not {"x", "y", "z"} <= set(columns):
        return None
    if fmt == "ascii":  # one line per element: skip those of the elements before the vertices
        return _ply_ascii_nonfinite(handle.read(), sum(element[1] for element in elements[:k]), count, columns)
    endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    before = [kind for element in elements[:k] for _, kind in element[2]]
    if endian is None or None in before:
        return None
    handle.seek(sum(element[1] * np.dtype([(f"p{i}", kind) for i, (_, kind) in enumerate(element[2])]).itemsize
                    for element in elements[:k]), os.SEEK_CUR)
    table = np.fromfile(handle, dtype=np.dtype([(name, endian + kind) for name, kind in properties]), count=count)
    if len(table) < count:
        return None
    return _count_nonfinite(np.column_stack([table["x"], table["y"], table["z"]]))


def _numbers(text):
    """The whitespace-separated numbers of ``text`` as float64, or None if one does not parse."""
    import warnings

    import numpy as np

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)  # numpy 1.x: text it could not read
            return np.fromstring(text, sep=" ")
    except (ValueError, DeprecationWarning):
        return None


def _ply_ascii_nonfinite(data, skip, count, columns):
    import numpy as np

    ends = np.flatnonzero(np.frombuffer(data, np.uint8) == ord("\n"))
    if not data.endswith(b"\n"):
        ends = np.append(ends, len(data))
    if len(ends) < skip + count or count == 0:
        return None if count else 0
    block = data[ends[skip - 1] + 1 if skip else 0:ends[skip + count - 1]]
    if not any(byte in block for byte in _SUSPECT_BYTES):
        return 0
    values = _numbers(block)
    if values is None or values.size != count * len(columns):
        return None
    table = values.reshape(count, len(columns))
    return _count_nonfinite(table[:, [columns.index(axis) for axis in ("x", "y", "z")]])


def _stl_nonfinite(handle):
    """STL, binary (80-byte header, triangle count, 50-byte triangles) or ASCII ("vertex x y z")."""
    import numpy as np

    head = handle.read(84)
    size = os.fstat(handle.fileno()).st_size
    if len(head) == 84 and 84 + 50 * int.from_bytes(head[80:84], "little") == size:  # binary, even if it
        # starts with "solid" as some exporters' headers do
        record = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attributes", "<u2")])
        triangles = np.fromfile(handle, dtype=record)
        return _count_nonfinite(triangles["corners"].reshape(-1, 3), distinct=True)
    if not head.lstrip().lower().startswith(b"solid"):
        return None
    return _text_nonfinite(re.findall(rb"vertex[ \t]+([^\n]*)", _mapped(handle)), distinct=True)


# --------------------------------------------------------------------------- Blender side

def _blender_message(error):
    """``RuntimeError("Error: why\\n")`` from an operator -> ``"why"``.

    An exception inside an operator's Python code reaches the script as a RuntimeError whose
    text is the whole traceback: its last line says what happened. A Ctrl-C or SIGTERM that
    arrived meanwhile (Python raised KeyboardInterrupt in the operator) is raised again here.
    """
    text = str(error).strip()
    for prefix in ("Error: ", "Warning: "):
        if text.startswith(prefix):
            text = text[len(prefix):]
    lines = [line.strip() for line in text.split("\n") if line.strip()]
    if lines and lines[-1].startswith("Location: "):  # where the operator was called from
        lines.pop()
    if lines and "Traceback (most recent call last)" in lines[0]:
        if lines[-1].startswith("KeyboardInterrupt") or _signalled is not None:
            raise KeyboardInterrupt
        return lines[-1]
    return " ".join(lines[0].split()) if lines else type(error).__name__


#: The add-on's background progress lines (``operators.common.Progress``): passed on at once.
_PROGRESS_LINE = re.compile(r"^Lapis .*: [\d,]+ of [\d,]+ done, [\d.]+ s$")


@contextlib.contextmanager
def _blender_output(where=None):
    """Collect what Blender's C code and the operators print meanwhile (both to stdout and to
    stderr: the importers log their errors there), then sort it: its ``Warning:`` lines (Lapis'
    reports of degraded results: modifiers left out, bow-tie vertices, flipped triangles, a solver
    that stopped early) and the WARNING lines of Blender's log (an importer that dropped faces:
    :data:`_LOG_LINE`) are warnings on stderr, named after ``where`` (the input), also with
    ``--quiet``; an ``Error:`` report (or log ERROR) of a call that still succeeded too; the rest
    is progress on stdout, dropped with ``--quiet`` (:data:`_quiet`). An ``Error:`` line of a call
    that failed, and anything printed while a signal stops the run (the KeyboardInterrupt
    traceback of the operator it hit), are left out, on stdout too: the one-line message of the
    script says what happened.
    The add-on's own progress lines of a long call (:data:`_PROGRESS_LINE`) are passed on as
    they come, through a pipe read by a thread: held back to the call's end, they would say
    nothing about a step that runs for minutes."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    read_end, write_end = os.pipe()
    collected = []

    def relay():
        with os.fdopen(read_end, "rb") as pipe:
            for raw in pipe:
                line = raw.decode("utf-8", "replace").rstrip("\r\n")
                if _PROGRESS_LINE.match(line):
                    if not _quiet and _signalled is None:
                        os.write(saved[0], (_line_prefix + line + "\n").encode("utf-8"))
                else:
                    collected.append(line)

    reader = threading.Thread(target=relay, name="lapis_batch_output", daemon=True)
    reader.start()
    failed = False
    try:
        os.dup2(write_end, 1)
        os.dup2(write_end, 2)
        os.close(write_end)  # (fds 1 and 2 hold the pipe now; restoring them ends the reader)
        try:
            yield
        except BaseException:
            failed = True
            raise
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        reader.join()
        for fd in saved:
            os.close(fd)
        text = "\n".join(collected)
        if _signalled is None and not (failed and "KeyboardInterrupt" in text):
            _pass_on(text, where, failed)


#: A warning or error of Blender's own log ("00:00.492  io.obj  | WARNING Invalid vertex index
#: 99999 (valid range [0, 4)), ignoring face"): the importers say so when they drop faces.
_LOG_LINE = re.compile(r"^[\d:.]+\s+(?P<logger>\S+)\s+\|\s+(?P<level>WARNING|ERROR|FATAL)\s+(?P<message>.*\S)\s*$")
#: The log's format before Blender 5.0 ("WARN (io.obj): source/.../obj_import_file_reader.cc:258
#: geom_add_polygon: Invalid vertex index 275 (valid range [0, 266)), ignoring face", 4.5).
_OLD_LOG_LINE = re.compile(r"^(?P<level>WARN|ERROR|FATAL) \((?P<logger>[^)\s]+)\): \S+:\d+ [^:\s]+: (?P<message>.*\S)\s*$")
#: The same warning of Blender 4.2's OBJ importer, which printed it without the log's prefix.
_DROPPED_FACE = re.compile(r"^Invalid (vertex|UV|normal|texture coordinate) index .*, ignoring face$", re.IGNORECASE)


#: Warnings of one kind (:func:`_warning_kind`) passed on per Blender call; the rest are counted.
MAX_ALIKE_WARNINGS = 20
#: Control characters (ESC, NUL, ...; not tab) in Blender's output: a binary file read as text
#: puts them in its messages, and a terminal would act on them.
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def _warning_kind(message):
    """``"io.obj: OBJ element not recognized"`` of ``"io.obj: OBJ element not recognized: 'x'"``:
    the message up to what it quotes or counts."""
    logger, _, rest = message.partition(": ")
    return f"{logger}: {_KIND_END.split(rest, maxsplit=1)[0].strip()}"


#: Where a warning's kind ends (:func:`_warning_kind`): a colon, a quote or a digit.
_KIND_END = re.compile(r"""[:'"\d]""")


def _pass_on(text, where, failed):
    """Blender's output, sorted as :func:`_blender_output` says. Log lines that differ only in
    their numbers (one per dropped face: thousands) are one warning with their count; the
    others like it stay in the progress. Of the log's warnings of one kind that differ in more
    (a binary file named .obj: one per "line" of it, 11,000), the first
    :data:`MAX_ALIKE_WARNINGS` are passed on and the rest counted in one more. Control
    characters are shown as "?"."""
    named = f"{where}: " if where else ""
    warnings, alike, kinds = [], {}, {}
    text = _CONTROL.sub("?", text)
    for line in text.splitlines():
        log = _LOG_LINE.match(line) or _OLD_LOG_LINE.match(line)
        if log is None and _DROPPED_FACE.match(line.strip()):
            message = f"io.obj: {line.strip()}"
        elif log is not None and not (failed and not log["level"].startswith("WARN")):
            message = f"{log['logger']}: {log['message']}"
        else:
            message = None
        if message is not None:
            shape = re.sub(r"\d+", "#", message)
            kind = _warning_kind(message)
            if shape in alike:
                alike[shape][1] += 1
                if not _quiet:
                    _echo(line)
            elif kinds.get(kind, 0) >= MAX_ALIKE_WARNINGS:
                kinds[kind] += 1
            else:
                kinds[kind] = kinds.get(kind, 0) + 1
                alike[shape] = [message, 0]
                warnings.append(alike[shape])
        elif line.startswith("Warning: "):
            warnings.append([line[len("Warning: "):].strip(), 0])
        elif line.startswith("Error: "):
            if not failed:  # (a failed call's error is the script's own one-line message)
                warnings.append([line[len("Error: "):].strip(), 0])
        elif not _quiet and line.strip():
            _echo(line)
    for message, more in warnings:
        _warn(named + message + (f" (and {more:,} more like it)" if more else ""))
    for kind, n in kinds.items():
        if n > MAX_ALIKE_WARNINGS:
            _warn(f"{named}{kind}: {n - MAX_ALIKE_WARNINGS:,} more warnings of this kind left out")


#: ``--quiet``: Blender's own output is dropped too (see :func:`_blender_output`).
_quiet = False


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
        imported = sum(len(o.data.vertices) for o in objects)
        self.dropped_vertices = max(0, in_file.get("vertices", imported) - imported)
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
        """Remove value attributes (and their colours) that no longer describe the moved mesh."""
        dropped = set()
        for mesh in {o.data for o in objects}:
            for name in VALUE_ATTRIBUTES:
                # (a Lapis PLY read back has its colours as float properties, one per channel)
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
        if obj.type == "MESH" and obj.parent is None and                 np.allclose(np.array(obj.matrix_world, dtype=np.float64), turn, rtol=0.0, atol=1e-6):
            obj.data.transform(Matrix(_OBJ_TO_BLENDER))
            obj.matrix_world = Matrix.Identity(4)
    bpy.context.view_layer.update()


def _warn(message):
    """A result that is written but degraded, or not all the user asked for: one line on stderr
    (also with --quiet: a pipeline must be able to see it). A --jobs worker's stderr is its
    crash log, so there they go into the input's record (:data:`_warnings`), for the parent."""
    line = f"lapis_batch: warning: {message}"
    if _warnings is not None:
        _warnings.append(line)
    else:
        _stderr_line(line)


def _stderr_line(line):
    """A warning or error line on stderr, kept for --report too."""
    if _report is not None:
        _report["warnings" if line.startswith("lapis_batch: warning: ") else "errors"].append(line)
    print(line, file=sys.stderr, flush=True)


#: --report: what the run did, filled as it goes (see :func:`write_report`), else None.
_report = None
#: The inputs being processed now (a --jobs run: those sent to a worker that has not answered yet).
_in_progress = set()


def _report_path(argv):
    """The ``--report`` argument, read ahead of the parse, so that a usage error the parse finds
    is reported in it too (a pipeline must not read an earlier run's report as this one's)."""
    for k, arg in enumerate(argv):
        if arg == "--":
            break
        if arg == "--report" and k + 1 < len(argv):
            return argv[k + 1]
        if arg.startswith("--report="):
            return arg[len("--report="):]
    return None


def _check_report_path(path):
    """``BatchError`` (usage) unless ``path`` is a .json file that can be written: any other name
    could be an input or an output (a mesh, a .npy or .csv), which the report would replace."""
    if os.path.splitext(path)[1].lower() != ".json":
        raise BatchError(f"--report {path}: the report must be a .json file", EXIT_USAGE)
    if os.path.isdir(path):
        raise BatchError(f"--report {path}: is a folder", EXIT_USAGE)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as error:
        raise BatchError(f"--report {path}: cannot make its folder: {error.strerror or error}", EXIT_USAGE) from None
    if not os.access(folder, os.W_OK):
        raise BatchError(f"--report {path}: its folder cannot be written", EXIT_USAGE)


def write_report(path, code, status="finished"):
    """Write --report's JSON (atomically: a reader never sees half of it). ``status`` "running",
    ``code`` None: the stub written as the run starts, which a killed run (SIGKILL, the OOM killer)
    leaves in place of an earlier run's report. Every input of the plan is listed: those the run
    did not get to are "not run", those it was on when a signal stopped it "interrupted"."""
    report = dict(_report, status=status, exit_code=code)
    planned, records = report.pop("planned", []), list(report["inputs"])
    records += [None] * (len(planned) - len(records))
    for k, record in enumerate(records):
        if record is None and k < len(planned):
            records[k] = {"input": planned[k], "status": "interrupted" if planned[k] in _in_progress else "not run",
                          "vertices": None, "seconds": 0.0, "outputs": []}
    # (a --jobs worker's warnings came with its record: they are in the run's list already)
    report["inputs"] = [{k: v for k, v in r.items() if k != "warnings"} for r in records if r]
    if not report.pop("committed", True):  # all or nothing, and not all: none of it was written
        report["inputs"] = [dict(r, status="withheld", outputs=[]) if r["status"] == "ok" else r
                            for r in report["inputs"]]
    report["written"] = sorted({os.path.abspath(f) for r in report["inputs"] if r.get("status") == "ok"
                                for f in r.get("outputs", ())})
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.lapis-tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as handle:
            json.dump(report, handle, indent=1, default=str)
            handle.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


#: In a --jobs worker: the warnings of the input it is on (see :func:`_warn`), else None.
_warnings = None


def _echo(line):
    """A progress line on stdout (see :func:`_logger`), named after its input in a --jobs worker,
    whose lines interleave with the other workers' (:data:`_line_prefix`)."""
    if _line_prefix and line.startswith("lapis: " + _line_prefix):  # (name the input once)
        line = line[len("lapis: " + _line_prefix):]
    print(_line_prefix + line, flush=True)


#: In a --jobs worker: "INPUT: " for the input it is on, put before each of its progress lines.
_line_prefix = ""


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


def _unique_safe_names(names):
    """``{name: file-name part}``, distinct even where :func:`_safe` makes two names alike
    ("Ball A", "Ball_A" -> "Ball_A", "Ball_A-2"), compared without case (macOS, Windows)."""
    parts, taken = {}, set()
    for name in names:
        part, k = _safe(name), 1
        while (part if k == 1 else f"{part}-{k}").lower() in taken:
            k += 1
        part = part if k == 1 else f"{part}-{k}"
        taken.add(part.lower())
        parts[name] = part
    return parts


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
    """Blender's PLY exporter must have written every value attribute as a vertex property."""
    with open(tmp, "rb") as handle:
        head = handle.read(8192).split(b"end_header")[0].decode("ascii", "replace")
    wanted = {name for o in objects for name in VALUE_ATTRIBUTES if _is_point_float(o.data, name)}
    written = {line.split()[-1] for line in head.splitlines() if line.startswith("property ")}
    missing = sorted(wanted - written)
    if missing:
        raise BatchError(f"Blender's PLY exporter did not write {', '.join(missing)}")


def _mesh_counts(bpy, objects, evaluated=False):
    """(vertices, faces, face corners) the exporters write for ``objects``: their evaluated meshes'
    with ``evaluated`` (modifiers applied), else their own."""
    vertices = faces = corners = 0
    depsgraph = bpy.context.evaluated_depsgraph_get() if evaluated else None
    for obj in objects:
        mesh = obj.evaluated_get(depsgraph).data if evaluated else obj.data
        vertices, faces, corners = vertices + len(mesh.vertices), faces + len(mesh.polygons), corners + len(mesh.loops)
    return vertices, faces, corners


def _check_complete(fmt, tmp, counts):
    """``BatchError`` unless the PLY or OBJ file ``tmp`` is whole: Blender's exporters do not
    report a short write (a full disk left a truncated PLY, an empty OBJ, and the run exited 0).

    A PLY's size must be what its header makes it (a binary one: each element's count times its
    record size; the faces' lists from ``counts``, the exported meshes' (vertices, faces, face
    corners), else at least three corners each; an ASCII one: a line per element); an OBJ must
    hold a ``v`` line per vertex and an ``f`` line per face of ``counts``, and end its last line.
    Counts bytes, not numbers (0.01 s at a million vertices)."""
    with open(tmp, "rb") as handle:
        problem = (_ply_short if fmt == "ply" else _obj_short)(handle, counts)
    if problem:
        raise BatchError(f"cannot write {tmp}: Blender's {fmt.upper()} exporter wrote {problem} "
                         "(disk full?)")


def _count_in(handle, patterns, start=b"\n"):
    """How often each of ``patterns`` (non-empty bytes) occurs in the rest of the file (read in
    16 MB pieces), ``start`` put before it (a line start: ``b"\\nv "`` counts the first line too)."""
    found, tail = [0] * len(patterns), start
    keep = max(len(p) for p in patterns) - 1  # (enough to finish any pattern the piece cut)
    for chunk in iter(lambda: handle.read(1 << 24), b""):
        piece = tail + chunk
        for k, pattern in enumerate(patterns):
            # Those wholly in the carried tail were counted with the piece before (or are start's).
            found[k] += piece.count(pattern) - tail.count(pattern)
        tail = piece[len(piece) - keep:] if keep else b""  # (piece[-0:] would be all of it)
    return found


def _ply_short(handle, counts):
    """What a PLY file lacks (see :func:`_check_complete`), or None when it is whole."""
    size = os.fstat(handle.fileno()).st_size
    head = handle.read(1 << 16)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return f"{size:,} bytes and no whole header"
    body = end + len(b"end_header\n")
    fmt, elements = None, []  # [name, count, fixed record size, [(count size, index size)] of its lists]
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if words[:1] == ["format"] and len(words) > 1:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3:
            elements.append([words[1], int(words[2]), 0, []])
        elif words[:1] == ["property"] and elements and len(words) >= 3:
            sizes = [int(_PLY_TYPES.get(kind, "i0")[1:]) for kind in words[1:-1] if kind != "list"]
            if words[1] == "list" and len(sizes) == 2:
                elements[-1][3].append(tuple(sizes))
            elif sizes:
                elements[-1][2] += sizes[0]
    total = sum(count for _, count, _, _ in elements)
    if fmt == "ascii":
        handle.seek(body)
        [lines] = _count_in(handle, [b"\n"], b"")
        handle.seek(max(size - 1, 0))
        if lines < total or (total and handle.read(1) != b"\n"):
            return f"{min(lines, total):,} of its {total:,} element lines"
        return None
    expected = body
    _, faces, corners = counts
    for name, count, fixed, lists in elements:
        expected += count * fixed
        for count_size, index_size in lists:
            if name == "face" and count == faces:  # (each polygon as it is: export_triangulated_mesh=False)
                expected += count * count_size + corners * index_size
            else:
                expected += count * (count_size + 3 * index_size)  # (at least a triangle each)
    if size < expected:
        return f"{size:,} of its {expected:,} bytes"
    return None


def _obj_short(handle, counts):
    """What an OBJ file lacks (see :func:`_check_complete`), or None when it is whole."""
    vertices, faces, _ = counts
    size = os.fstat(handle.fileno()).st_size
    found_v, found_f = _count_in(handle, [b"\nv ", b"\nf "])
    handle.seek(max(size - 1, 0))
    if found_v < vertices or found_f < faces or not size or handle.read(1) != b"\n":
        return f"{size:,} bytes: {found_v:,} of its {vertices:,} vertices, {found_f:,} of its {faces:,} faces"
    return None


# --------------------------------------------------------------------------- one input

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
    ``claims``: the run's :class:`Claims`, shared by all its inputs. After a commit SIGTERM and
    SIGINT stay held: the caller keeps the record, then calls :func:`_honour_held_signal`."""
    outputs = Outputs(claims)
    stats = {}
    start = time.perf_counter()
    record = {"input": inp.path, "status": "FAILED", "vertices": None, "outputs": [], "error": None}
    try:
        run_input(session, plan, inp, outputs, log, stats)
        record["outputs"] = outputs.commit(log, hold=True)  # (the caller honours a held signal)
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


class Outputs:
    """Outputs of one transaction (the whole run, or one input): written as temporary files next
    to their targets (``stage``), renamed into place together at the end (``commit``), or removed
    (``discard``).

    A failed transaction leaves no output file, partial or complete, and no temporary file.
    Temporary names are ``.<stem>.lapis-tmp-<tag>-<pid>-<k><ext>`` (``tag``: :data:`PROCESS_TAG`):
    if the process dies, the parent of a worker removes them by its pid, and a killed single
    process's are removed by the next run (:func:`remove_dead_temporaries`).
    """

    def __init__(self, claims=None):
        self.staged = []   # (final path, temporary path)
        self.created = []  # folders this run made, deepest first
        self.claims = claims if claims is not None else Claims()
        self.claimed = []  # (final path, input): given back if the transaction fails

    def stage(self, items, owner):
        """Write ``items`` [(final path, writer)] of the input ``owner`` as temporary files."""
        for final, writer in items:
            folder, name = os.path.split(os.path.abspath(final))
            self.claims.claim(final, owner)
            self.claimed.append((final, owner))
            if any(os.path.abspath(done) == os.path.abspath(final) for done, _ in self.staged):
                raise BatchError(f"{owner}: two of its outputs would be written to {final}")
            self._make_folder(folder)
            remove_dead_temporaries(folder)
            tmp = os.path.join(folder, _temporary_name(folder, name, len(self.staged)))
            self.staged.append((final, tmp))
            try:
                writer(tmp)
            except OSError as error:
                raise BatchError(f"cannot write {final}: {error.strerror or error}") from None
            except BatchError as error:  # an exporter's message names the temporary file
                raise BatchError(str(error).replace(tmp, final), error.code) from None
            if not os.path.isfile(tmp):
                raise BatchError(f"cannot write {final}: the exporter wrote nothing")
            _test_crash_hook(name)
        return len(items)

    def commit(self, log, hold=False):
        """Rename the staged files into place; returns their final paths. SIGTERM and SIGINT wait
        until the last rename (all or nothing); with ``hold`` until the caller, having kept the
        record of what was written, calls :func:`_honour_held_signal` (the run's own commits:
        without it, a signal between the renames and that record made the report say nothing
        was written). Without ``hold`` (a test's commit) they are let go at the end."""
        with _signals_held(defer=True, keep=hold):
            for final, _ in self.staged:  # before any rename: all or nothing
                if os.path.isdir(final):
                    raise BatchError(f"cannot write {final}: a folder of that name is in the way")
            written = []
            for final, tmp in self.staged:
                try:
                    os.replace(tmp, final)
                except FileNotFoundError:
                    raise BatchError(f"cannot write {final}: its temporary file {os.path.basename(tmp)} was "
                                     "removed meanwhile (by another program)") from None
                written.append(final)
                _files_written.append(final)
                log(f"  wrote {final}")
                _test_crash_hook(os.path.basename(final), "commit")
            self.staged, self.created, self.claimed = [], [], []
        for final in written:  # (still held: until the caller has kept its record)
            _test_crash_hook(os.path.basename(final), "committed")
        return written

    def discard(self):
        for _, tmp in self.staged:
            if os.path.exists(tmp):
                os.remove(tmp)
        # A failed input writes none of its files: holding their names would fail another input
        # that writes one of them for nothing.
        for final, owner in self.claimed:
            self.claims.release(final, owner)
        self.claimed = []
        # A --jobs worker leaves the folders: another worker may be about to write into them
        # (the parent removes the empty ones at the end of the run).
        for folder in self.created if not _IN_WORKER else ():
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
                try:
                    os.mkdir(path)
                except FileExistsError:  # another --jobs worker made it just now
                    if not os.path.isdir(path):
                        raise
                    continue
                self.created.insert(0, path)
        except OSError as error:
            raise BatchError(f"cannot create folder {path}: {error.strerror or error}") from None


class Claims:
    """Which input of the run each output file belongs to, so that no input overwrites another's.

    Names that depend on the file's content (<stem>.<object>.ply of an OBJ or .blend with several
    objects) are known only once it is read, after :func:`parse_args` compared what it could: an
    output is claimed when it is staged, and an input whose output another input claimed first
    fails, none of its files written. With ``folder`` (a --jobs run's job folder) the claims are
    files there, shared by the worker processes: ``os.link`` of a finished file makes a claim
    atomically, so two workers cannot both get the same name.
    """

    def __init__(self, folder=None):
        self.folder = folder
        self.owners = {}  # normalised final path -> input

    def claim(self, final, owner):
        key = os.path.normcase(os.path.abspath(final))
        other = self.owners.get(key)
        if other is None and self.folder is not None:
            other = self._claim_file(key, owner)
        if other is None:
            other = owner
        if other == owner or self.folder is None:  # (a worker's claim file can be released meanwhile)
            self.owners[key] = other
        if other != owner:
            raise BatchError(f"{owner}: its output {final} would also be {other}'s output in this run "
                             "(rename one of them, or give them different --out folders)")

    def release(self, final, owner):
        """Give up ``owner``'s claim of ``final`` (its input failed: the file is not written)."""
        key = os.path.normcase(os.path.abspath(final))
        if self.owners.get(key) != owner:
            return
        del self.owners[key]
        if self.folder is not None:
            name = self._claim_name(key)
            # (no other worker replaces a claim file that exists: what it holds is still ours)
            with contextlib.suppress(OSError):
                if self._read_claim(name) == owner:
                    os.remove(name)

    def _claim_name(self, key):
        return os.path.join(self.folder, hashlib.sha1(key.encode("utf-8", "surrogateescape")).hexdigest())

    @staticmethod
    def _read_claim(name):
        with open(name, encoding="utf-8", errors="surrogateescape") as handle:
            return handle.read()

    def _claim_file(self, key, owner):
        """The input owning ``key`` after trying to claim it for ``owner`` (shared claims)."""
        os.makedirs(self.folder, exist_ok=True)
        name = self._claim_name(key)
        draft = f"{name}.{os.getpid()}"
        with open(draft, "w", encoding="utf-8", errors="surrogateescape") as handle:
            handle.write(owner)
        try:
            while True:
                try:
                    os.link(draft, name)  # fails if another worker claimed it first
                except FileExistsError:
                    pass
                try:
                    return self._read_claim(name)
                except FileNotFoundError:  # released meanwhile (its input failed): try again
                    continue
        finally:
            os.remove(draft)


def _process_tag():
    """8 hex digits naming the host and the pid namespace this process runs in: a pid means a
    process only there (a container, another machine writing to the same NFS folder have their
    own). Without /proc (not Linux), the host alone."""
    try:
        namespace = os.readlink("/proc/self/ns/pid")
    except OSError:
        namespace = ""
    return hashlib.sha1(f"{socket.gethostname()}|{namespace}".encode()).hexdigest()[:8]


#: See :func:`_process_tag`.
PROCESS_TAG = _process_tag()


def _temporary_mark(pid):
    """What a staged file's name holds after its stem: ``lapis-tmp-<tag>-<pid>``."""
    return f"lapis-tmp-{PROCESS_TAG}-{pid}"


def _temporary_name(folder, name, k):
    """``.<stem>.lapis-tmp-<tag>-<pid>-<k><ext>`` for the output ``name``; its stem cut short when
    that would be longer than the folder's longest name (255 bytes: 30 more than ``name``, so a
    valid name of 226 bytes or more failed, blaming the final file)."""
    stem, ext = os.path.splitext(name)
    tail = f".{_temporary_mark(os.getpid())}-{k}{ext}"
    try:
        longest = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        longest = 255
    room = longest - 1 - len(os.fsencode(tail))
    if len(os.fsencode(stem)) > room:  # (no half UTF-8 character; the pid and k keep it unique)
        stem = os.fsencode(stem)[:max(room, 0)].decode("utf-8", "ignore") or "x"
    return f".{stem}{tail}"


#: The name of a staged file, ``.<stem>.lapis-tmp-<tag>-<pid>-<k><ext>`` (see :class:`Outputs`).
_TEMPORARY = re.compile(r"\..+\.lapis-tmp-(?P<tag>[0-9a-f]{8})-(?P<pid>[0-9]+)-[0-9]+(\.[^.]+)?")
#: Folders :func:`remove_dead_temporaries` has cleaned in this process.
_swept = set()


def remove_dead_temporaries(folder):
    """Remove the staged files in ``folder`` of processes that no longer run.

    A --jobs worker that dies is cleaned up after by its parent, but a single process that is
    killed (SIGKILL, the OOM killer, a power cut) leaves its hidden temporary files behind for
    good. Their names carry the pid and :data:`PROCESS_TAG`: a file of this host and pid
    namespace whose process is gone (``os.kill(pid, 0)`` finds no such process) is such a
    leftover; one of a running process (another run writing here now, or a pid reused since), or
    of another host or container (whose pids mean other processes), is left alone. Once per
    folder and process; POSIX only (on Windows ``os.kill`` would terminate the process instead of
    probing it).
    """
    if os.name != "posix" or folder in _swept:
        return
    _swept.add(folder)
    try:
        names = os.listdir(folder)
    except OSError:
        return
    for name in names:
        match = _TEMPORARY.fullmatch(name)
        if match is None or match["tag"] != PROCESS_TAG or _process_runs(int(match["pid"])):
            continue
        with contextlib.suppress(OSError):  # (gone already: another run cleaned it meanwhile)
            os.remove(os.path.join(folder, name))


#: A --jobs run's folder for its plan, results and claims: ``lapis-batch-<tag>-<pid>-<random>``
#: in the temporary folder (TMPDIR), removed at the end of the run.
_JOB_PREFIX = "lapis-batch-"
_JOB_FOLDER = re.compile(r"lapis-batch-(?P<tag>[0-9a-f]{8})-(?P<pid>[0-9]+)-[^/]+")


def remove_dead_job_folders(root=None):
    """Remove the job folders (:data:`_JOB_FOLDER`) of --jobs runs that were killed (SIGKILL: no
    clean-up of their own), as :func:`remove_dead_temporaries` does their staged files: this host
    and pid namespace's, whose process is gone and that no process names on its command line (a
    killed run's workers finish the input they are on). Linux reads /proc for that; elsewhere
    the pid alone decides. POSIX only."""
    root = root or tempfile.gettempdir()
    if os.name != "posix":
        return
    try:
        names = os.listdir(root)
    except OSError:
        return
    dead = [os.path.join(root, name) for name in names if (match := _JOB_FOLDER.fullmatch(name))
            and match["tag"] == PROCESS_TAG and not _process_runs(int(match["pid"]))]
    if dead and os.path.isdir("/proc"):
        for pid in os.listdir("/proc"):
            if not dead:
                break
            if not pid.isdigit():
                continue
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as handle:
                    cmdline = handle.read()
            except OSError:
                continue
            dead = [folder for folder in dead if os.fsencode(folder) not in cmdline]
    for folder in dead:
        shutil.rmtree(folder, ignore_errors=True)


def _process_runs(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # another user's process (PermissionError), or not a pid we can ask about
        return True
    return True


def _test_crash_hook(name, point="stage"):
    """Tests only: LAPIS_BATCH_TEST_CRASH=<prefix> kills this process (as a crash would) right after
    staging an output whose file name starts with the prefix, to test the parent's clean-up;
    LAPIS_BATCH_TEST_SIGNAL=TERM sends SIGTERM instead (a scheduler stopping the job);
    LAPIS_BATCH_TEST_AT=commit does it right after renaming that output into place instead, and
    LAPIS_BATCH_TEST_AT=committed once all of the commit's renames are done."""
    prefix = os.environ.get("LAPIS_BATCH_TEST_CRASH")
    if prefix and name.startswith(prefix) and os.environ.get("LAPIS_BATCH_TEST_AT", "stage") == point:
        sys.stdout.flush()
        os.kill(os.getpid(), signal.Signals["SIG" + os.environ.get("LAPIS_BATCH_TEST_SIGNAL", "KILL")])


# --------------------------------------------------------------------------- runs

def _logger(plan):
    global _quiet
    _quiet = plan.quiet
    return (lambda line: None) if plan.quiet else _echo


def _open_session(plan, log):
    try:
        return Session(plan, log)
    except ImportError as error:
        raise BatchError(f"cannot import Blender's Python API ({error}): run inside Blender "
                         "(blender --background --python ...) or install the bpy module") from None


def run(plan):
    """Run the plan; returns the exit code (raises BatchError for a failed all-or-nothing run)."""
    if plan.skipped:
        n = len(plan.skipped)
        _logger(plan)(f"lapis: left out {n} mesh file{'s' if n != 1 else ''} in the output folder {plan.out_dir} "
                      "(an earlier run's outputs; name them to read them)")
    if "obj" in plan.formats and any(step.operator for step in plan.steps):
        # (progress, not a warning: the OBJ is as Blender writes it, but the next stage may assume more)
        _logger(plan)("lapis: note: OBJ outputs keep 6 decimals per coordinate, the values beside them "
                      "describe the float32 positions (PLY keeps those exactly)")
    if plan.independent:
        return run_independent(plan)
    return run_transaction(plan)


def run_transaction(plan):
    """All inputs or nothing, in this process: stops at the first failure, and then writes nothing."""
    log = _logger(plan)
    check_inputs(plan.inputs)
    session = _open_session(plan, log)
    total = time.perf_counter()
    outputs = Outputs()
    records = []
    if _report is not None:  # (all or nothing: written only once every input is done)
        _report.update(inputs=records, committed=False)
    try:
        for inp in plan.inputs:
            start, stats, before = time.perf_counter(), {}, len(outputs.staged)
            _in_progress.add(inp.path)
            try:
                run_input(session, plan, inp, outputs, log, stats)
            except BatchError as error:
                records.append({"input": inp.path, "status": "FAILED", "vertices": stats.get("vertices"),
                                "seconds": time.perf_counter() - start, "outputs": [], "error": str(error)})
                records += [{"input": rest.path, "status": "not run", "vertices": None, "seconds": 0.0,
                             "outputs": []} for rest in plan.inputs[len(records):]]
                raise
            records.append({"input": inp.path, "status": "ok", "vertices": stats.get("vertices"),
                            "seconds": time.perf_counter() - start,
                            "outputs": [final for final, _ in outputs.staged[before:]]})
            _in_progress.discard(inp.path)
            if stats.get("dropped_vertices"):
                records[-1]["dropped_vertices"] = stats["dropped_vertices"]
        written = outputs.commit(log, hold=True)
        if _report is not None:
            _report["committed"] = True
        _honour_held_signal()  # (one that came during the renames: they are all done, and reported)
    finally:
        outputs.discard()
        session.close()
    seconds = time.perf_counter() - total
    log(f"lapis: {len(written)} file{'s' if len(written) != 1 else ''} written in {seconds:.2f} s")
    if len(records) > 1:
        print(summary_table(records, plan.out_dir), flush=True)
    print(f"Outputs in {os.path.abspath(plan.out_dir)}", flush=True)
    return EXIT_OK


def run_independent(plan):
    """Each input on its own (--keep-going, --jobs): failures are reported, the others go on."""
    log = _logger(plan)
    total = time.perf_counter()
    records = [None] * len(plan.inputs)
    if _report is not None:  # (filled as inputs finish: a run stopped halfway reports what it did)
        _report["inputs"] = records
    for i, inp in enumerate(plan.inputs):
        if inp.problem:
            records[i] = {"input": inp.path, "status": "FAILED", "vertices": None, "seconds": 0.0,
                          "outputs": [], "error": inp.problem}
    todo = [i for i, record in enumerate(records) if record is None]
    workers = min(plan.jobs, len(todo))
    if workers > 1:
        if any(step.deferred or _one_ended_range(step) for step in plan.steps):  # a usage error must
            with _signals_held():  # (as in Session)
                import bpy  # noqa: F401  (stop the run before any work; only for what the table cannot say)
                from _lapis import ensure_lapis

                ensure_lapis()
            resolve_steps(plan.steps, bpy)
        WorkerPool(plan, workers, log).run(todo, records)
    elif todo:
        session = _open_session(plan, log)
        claims = Claims()
        try:
            for i in todo:
                _in_progress.add(plan.inputs[i].path)
                records[i] = process_one(session, plan, plan.inputs[i], log, claims)
                _in_progress.discard(plan.inputs[i].path)
                _report_done(log, i, records, len(records))
                _honour_held_signal()  # (one that came while its outputs were renamed into place)
        finally:
            session.close()
    # (an input that failed on another's output name: that file is this run's, not an earlier run's)
    written = {os.path.abspath(path) for record in records for path in record["outputs"]}
    for inp, record in zip(plan.inputs, records):
        if record["status"] != "ok":
            record["error"] = (record["error"] or "") + _earlier_outputs_note(plan, inp, written)
    failed = [r for r in records if r["status"] != "ok"]
    print(summary_table(records, plan.out_dir), flush=True)
    n = sum(len(r['outputs']) for r in records)
    print(f"lapis: {len(records) - len(failed)} ok, {len(failed)} FAILED, "
          f"{_plural(n, 'file')} written in {time.perf_counter() - total:.2f} s "
          f"({workers if workers > 1 else 1} process{'es' if workers > 1 else ''})", flush=True)
    if n:  # (every input failed: no folder to point to, it may not even exist)
        print(f"Outputs in {os.path.abspath(plan.out_dir)}", flush=True)
    for record in failed:
        _stderr_line(f"lapis_batch: error: {record['error']}")
    return EXIT_FAILED if failed else EXIT_OK


def earlier_outputs(plan, inp):
    """Files in the output folder named as ``inp``'s outputs are (<stem>.*, .ply .obj .blend .npy
    .csv) for a failed input: this run wrote none for it, so they are an earlier run's.

    Not those of another input of this run whose stem extends this one's (<stem>.x.ply is input
    <stem>.x's). They are listed, not removed: they may be wanted (a good result of yesterday).
    """
    if _has_magic(inp.path) or os.path.isdir(inp.path):
        return []  # a pattern or folder without mesh files: no outputs of its own
    folder, stem = plan.folder(inp), plan.base_name(inp.path)
    others = [plan.base_name(other.path) + "." for other in plan.inputs
              if other is not inp and plan.folder(other) == folder and not _has_magic(other.path)
              and plan.base_name(other.path).startswith(stem + ".")]
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    extensions = {f".{ext}" for ext in OUTPUT_FORMATS + VALUE_FORMATS}
    # (--out the inputs' own folder: an input itself, part.obj or part.blend, is no one's output)
    inputs = {os.path.realpath(other.path) for other in plan.inputs if not other.problem or other is inp}
    return sorted(name for name in names
                  if name.startswith(stem + ".") and os.path.splitext(name)[1].lower() in extensions
                  and not any(name.startswith(other) for other in others)
                  and os.path.isfile(os.path.join(folder, name))
                  and os.path.realpath(os.path.join(folder, name)) not in inputs)


def _earlier_outputs_note(plan, inp, written=()):
    """" (an earlier run's b.ply, b.csv are still in out/)", or "" (see :func:`earlier_outputs`)."""
    names = [name for name in earlier_outputs(plan, inp)
             if os.path.abspath(os.path.join(plan.folder(inp), name)) not in written]
    if not names:
        return ""
    shown = ", ".join(names) if len(names) <= 4 else f"{', '.join(names[:3])} and {len(names) - 3} more"
    where = os.path.join(plan.folder(inp), "")  # "out/"
    return f" (an earlier run's {shown} {'is' if len(names) == 1 else 'are'} still in {where})"


def _report_done(log, i, records, total):
    record = records[i]
    what = "" if record["status"] == "ok" else f": {_short_error(record)}"
    log(f"lapis: ({sum(r is not None for r in records)}/{total}) {record['input']}: {record['status']} "
        f"in {record['seconds']:.2f} s{what}")


def _short_error(record):
    """The error without the input's name in front (the table has a column for it)."""
    error = record["error"] or ""
    prefix = f"{record['input']}: "
    return error[len(prefix):] if error.startswith(prefix) else error


def summary_table(records, out_dir):
    """input | status | vertices | time | outputs (relative to --out) or the one-line error."""
    rows = []
    for r in records:
        if r["status"] == "ok":
            detail = ", ".join(os.path.relpath(p, out_dir) for p in r["outputs"]) or "(no files)"
        else:
            detail = _short_error(r)
        vertices = f"{r['vertices']:,}" if r.get("vertices") is not None else "-"
        rows.append((r["input"], r["status"], vertices, f"{r.get('seconds', 0.0):.2f} s", detail))
    head = ("input", "status", "vertices", "time", "outputs / error")
    widths = [max(len(row[k]) for row in rows + [head]) for k in range(4)]
    lines = [f"lapis: summary of {len(records)} input{'s' if len(records) != 1 else ''}"]
    for row in [head] + rows:
        lines.append("  " + "  ".join([row[0].ljust(widths[0]), row[1].ljust(widths[1]),
                                       row[2].rjust(widths[2]), row[3].rjust(widths[3]), row[4]]).rstrip())
    return "\n".join(lines)


# --------------------------------------------------------------------------- worker processes

WORKER_FLAG = "--lapis-worker"


def worker_command(job_dir, script=None):
    """The command line of one worker: this script again, in a new Blender of the same kind.

    Under the bpy module ``sys.executable`` is the Python that has it; inside a Blender binary
    ``sys.executable`` is Blender's bundled Python (no bpy there), so the binary itself is run.
    """
    script = os.path.abspath(script or __file__)
    bpy = sys.modules.get("bpy")
    binary = getattr(getattr(bpy, "app", None), "binary_path", "") if bpy is not None else ""
    if binary:
        return [binary, "--background", "--factory-startup", "--python-exit-code", "1",
                "--python", script, "--", WORKER_FLAG, job_dir]
    return [sys.executable, script, WORKER_FLAG, job_dir]


class WorkerPool:
    """Up to ``workers`` long-lived worker processes, fed one input at a time over stdin.

    Each worker writes ``result-<i>.json`` in the job folder when input ``i`` is done (its outputs
    are committed by then); the worker's progress lines go to this process's stdout as they come.
    A worker that dies fails only the input it was on: its temporary files are removed here
    (they carry its pid), and a new worker takes the next input.
    """

    def __init__(self, plan, workers, log):
        self.plan, self.workers, self.log = plan, workers, log
        self.lock = threading.Lock()
        self.pending = []
        self.records = None
        self.job_dir = None
        self.procs = []
        self.existing = set()  # output folders that existed before the run

    def run(self, todo, records):
        self.records = records
        self.pending = list(todo)
        for i in todo:
            folder = os.path.abspath(self.plan.folder(self.plan.inputs[i]))
            while folder not in self.existing and os.path.isdir(folder):
                self.existing.add(folder)
                folder = os.path.dirname(folder)
        remove_dead_job_folders()
        self.job_dir = tempfile.mkdtemp(prefix=f"{_JOB_PREFIX}{PROCESS_TAG}-{os.getpid()}-")
        try:
            with open(os.path.join(self.job_dir, "plan.json"), "w") as handle:
                json.dump(self.plan.to_json(), handle)
            threads = [threading.Thread(target=self._slot, args=(k,), daemon=True) for k in range(self.workers)]
            for thread in threads:
                thread.start()
            for thread in threads:
                while thread.is_alive():
                    thread.join(0.2)  # short joins: Ctrl-C reaches the main thread
        except BaseException:
            with self.lock:
                self.pending.clear()
                procs = list(self.procs)
            for proc in procs:  # stop the workers; they discard their staged files (SIGINT/SIGTERM)
                if proc.poll() is None:
                    proc.terminate()
            for proc in procs:
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
            raise
        finally:  # no worker runs any more
            self._remove_empty_new_folders(todo)
            shutil.rmtree(self.job_dir, ignore_errors=True)  # (plan, results, the workers' claims)

    def _next(self):
        with self.lock:
            return self.pending.pop(0) if self.pending else None

    def _spawn(self, k, generation):
        err = open(os.path.join(self.job_dir, f"worker-{k}-{generation}.err"), "w+b")
        proc = subprocess.Popen(worker_command(self.job_dir), stdin=subprocess.PIPE, stdout=None, stderr=err,
                                text=True, bufsize=1)
        proc.lapis_err = err
        with self.lock:
            self.procs.append(proc)
        return proc

    def _slot(self, k):
        proc, generation = None, 0
        while True:
            i = self._next()
            if i is None:
                break
            inp = self.plan.inputs[i]
            if proc is None:
                generation += 1
                proc = self._spawn(k, generation)
            result = os.path.join(self.job_dir, f"result-{i}.json")
            start = time.perf_counter()
            with self.lock:
                _in_progress.add(inp.path)
            try:
                proc.stdin.write(json.dumps({"index": i, "path": inp.path, "subdir": inp.subdir}) + "\n")
                proc.stdin.flush()
            except OSError:
                pass  # it died already: reported below
            while not os.path.exists(result) and proc.poll() is None:
                time.sleep(0.02)
            if os.path.exists(result):
                with open(result) as handle:
                    record = json.load(handle)
            else:
                record = {"input": inp.path, "status": "FAILED", "vertices": None, "outputs": [],
                          "seconds": time.perf_counter() - start, "error": self._crash_message(proc, inp)}
                self._clean_after_crash(proc.pid, inp)
                proc.lapis_err.close()
                proc = None
            with self.lock:
                if record["status"] == "ok":
                    _files_written.extend(record["outputs"])
                for warning in record.get("warnings", ()):
                    _stderr_line(warning)
                self.records[i] = record
                _in_progress.discard(inp.path)
                _report_done(self.log, i, self.records, len(self.records))
        if proc is not None:
            try:
                proc.stdin.close()
            except OSError:
                pass
            proc.wait()
            proc.lapis_err.close()

    @staticmethod
    def _crash_message(proc, inp):
        code = proc.wait()
        if code < 0:
            try:
                how = f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"was killed by signal {-code}"
        else:
            how = f"exited with code {code}"
        proc.lapis_err.seek(0)
        lines = [line.strip() for line in proc.lapis_err.read().decode("utf-8", "replace").splitlines()
                 if line.strip()]
        last = f": {lines[-1]}" if lines else ""
        return f"{inp.path}: the worker process {how} while processing it{last}"

    def _clean_after_crash(self, pid, inp):
        """Remove what the dead worker staged for ``inp``. The folders it made are removed at the
        end of the run if still empty (now, another worker may be about to write into them)."""
        folder = os.path.abspath(self.plan.folder(inp))
        for tmp in glob.glob(os.path.join(glob.escape(folder), f".*.{_temporary_mark(pid)}-*")):
            with contextlib.suppress(OSError):
                os.remove(tmp)
        claims = os.path.join(self.job_dir, "claims")  # (none of its files was written)
        for name in glob.glob(os.path.join(glob.escape(claims), "*")):
            with contextlib.suppress(OSError):
                if "." not in os.path.basename(name) and Claims._read_claim(name) == inp.path:
                    os.remove(name)

    def _remove_empty_new_folders(self, todo):
        """Once no worker runs: the output folders this run made that stayed empty (failed inputs)."""
        for i in todo:
            folder = os.path.abspath(self.plan.folder(self.plan.inputs[i]))
            while folder not in self.existing and os.path.isdir(folder):
                try:
                    os.rmdir(folder)
                except OSError:
                    break
                folder = os.path.dirname(folder)


#: True in a --jobs worker process (see :meth:`Outputs.discard`).
_IN_WORKER = False
#: The signal that stopped the run (SIGTERM, SIGINT), once one has.
_signalled = None
#: While :func:`_signals_held` holds them off: the signals that came meanwhile, else None.
_held = None
#: A signal held through a commit, raised by :func:`_honour_held_signal` once its record is kept.
_deferred = None
#: The files this process (and its --jobs workers) renamed into place: the "terminated" line counts them.
_files_written = []
_HELD_SIGNALS = {signal.SIGTERM, signal.SIGINT}


def _stop_on(signum, frame):
    """SIGTERM and SIGINT handler: stop as Ctrl-C does, so that staged files are discarded and
    --jobs workers stopped (SIGTERM's default action would kill the process and leave both
    behind). While :func:`_signals_held` holds them off, only noted (a signal delivered to another
    thread, which the mask of this one does not stop)."""
    global _signalled
    if _held is not None:
        _held.append(signum)
        return
    _signalled = signum
    raise KeyboardInterrupt


@contextlib.contextmanager
def _signals_held(defer=False, keep=False):
    """Hold SIGTERM and SIGINT off while the body runs, then stop the run if one came meanwhile.

    For two windows where a KeyboardInterrupt does harm: Blender's start (``import bpy`` runs its
    load_scripts, which catches the exception and goes on: the run was done to the end and exited
    0, or left numpy half imported and crashed with SIGSEGV or failed its input with a bogus
    error) and Lapis' registration; and a commit's renames (stopped halfway, some of the files
    were in place while the run said none were). The signals are blocked in this thread
    (``pthread_sigmask``: Blender's threads started meanwhile inherit that) and noted by the
    handler when another thread gets one; a pending one is taken (``sigwait``) and raised as the
    handler would, at the end, or with ``defer`` only when :func:`_honour_held_signal` is called.
    With ``keep`` too, a body that ends normally leaves them held until then (the caller keeps the
    record of what the commit wrote first); one that raises lets them go, and the exception
    through. SIGTERM wins over SIGINT."""
    global _held, _held_since
    if _held is not None:  # (held already)
        yield
        return
    _held = []
    mask = hasattr(signal, "pthread_sigmask")
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS) if mask else None
    ended = False
    try:
        yield
        ended = True
    finally:
        if defer and keep and ended:
            _held_since = (previous,)  # (let go by _honour_held_signal)
        else:
            _let_signals_go(previous)
            if not defer:
                _honour_held_signal()


#: ``(mask,)``: the signal mask from before a deferred hold (:func:`_signals_held`) that is still
#: open (None in it without ``pthread_sigmask``), else None.
_held_since = None


def _let_signals_go(previous):
    """End a hold: take the pending signals, put the mask back to ``previous``, and note which came."""
    global _held, _deferred
    if previous is not None:
        for signum in sorted(signal.sigpending() & _HELD_SIGNALS):
            signal.sigwait({signum})
            _held.append(signum)
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
    came, _held = _held, None
    if came and _deferred is None:
        _deferred = signal.SIGTERM if signal.SIGTERM in came else came[0]


def _honour_held_signal():
    """End a deferred hold if one is open, and stop the run (KeyboardInterrupt, as :func:`_stop_on`)
    if a signal was held off meanwhile."""
    global _signalled, _deferred, _held_since
    if _held_since is not None:
        (previous,), _held_since = _held_since, None
        _let_signals_go(previous)
    if _deferred is not None:
        _signalled, _deferred = _deferred, None
        raise KeyboardInterrupt


def worker_main(job_dir):
    """A worker: read the plan, then process the inputs it is sent on stdin, one JSON line each."""
    global _IN_WORKER, _warnings, _line_prefix
    _IN_WORKER = True
    with open(os.path.join(job_dir, "plan.json")) as handle:
        plan = Plan.from_json(json.load(handle))
    log = _logger(plan)
    session = _open_session(plan, log)
    claims = Claims(os.path.join(job_dir, "claims"))  # (shared with the other workers)
    try:
        for line in sys.stdin:
            if not line.strip():
                continue
            task = json.loads(line)
            _warnings, _line_prefix = [], f"{task['path']}: "
            record = process_one(session, plan, Input(task["path"], task["subdir"]), log, claims)
            record["warnings"], _warnings, _line_prefix = _warnings, None, ""
            path = os.path.join(job_dir, f"result-{task['index']}.json")
            with open(path + ".tmp", "w") as handle:
                json.dump(record, handle)
            os.replace(path + ".tmp", path)
            _honour_held_signal()  # (one that came while its outputs were renamed: the parent has them now)
    finally:
        session.close()
    return EXIT_OK


# --------------------------------------------------------------------------- main

#: The relay between this process (and its --jobs workers) and a stdout pipe (see _relay_stdout).
_RELAY = """\
import os, signal
signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C and SIGTERM are for the run, which still has
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # lines to send: the relay ends when the run closes the pipe
reader_gone = False
while True:
    data = os.read(0, 65536)
    if not data:
        break
    while data and not reader_gone:
        try:
            data = data[os.write(1, data):]
        except BrokenPipeError:
            reader_gone = True  # (from now on only drain)
raise SystemExit(3 if reader_gone else 0)
"""


def _relay_stdout():
    """When stdout is a pipe, put a relay process between it and this process; returns the relay or None.

    A reader that goes away (``lapis_batch.py ... | head -1``) must stop the printing, not the run.
    Python would raise BrokenPipeError at the next progress line, and Blender 5's importers and
    exporters, which print with C++ ``fmt``, abort the whole process (SIGABRT, nothing written).
    The relay copies everything written to file descriptor 1 (this script's lines, Blender's, the
    workers') to the real stdout; once that fails it just drains, so no writer here ever sees the
    closed pipe. Errors go to stderr as always, and the exit code is the run's.
    """
    try:
        mode = os.fstat(1).st_mode
        if not (stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode)):
            return None  # a terminal or a file: nothing can close under us
        if not os.path.basename(sys.executable).lower().startswith("python"):
            return None  # (a relay that cannot start would close the pipe itself)
        sys.stdout.flush()
        relay = subprocess.Popen([sys.executable, "-I", "-S", "-c", _RELAY], stdin=subprocess.PIPE,
                                 stderr=subprocess.DEVNULL)
    except (OSError, ValueError):
        return None  # (no relay: printing to a closed pipe fails as it did before)
    relay.real_stdout = os.dup(1)
    relay.real_stderr = None
    try:
        same = os.path.samestat(os.fstat(1), os.fstat(2))
    except OSError:
        same = False
    if same:  # 2>&1: errors through the relay too, or they would overtake the lines before them
        sys.stderr.flush()
        relay.real_stderr = os.dup(2)
        os.dup2(relay.stdin.fileno(), 2)
    os.dup2(relay.stdin.fileno(), 1)
    relay.stdin.close()
    return relay


def _end_relay(relay):
    """Let the relay pass on the rest and finish, then give this process its stdout back (or
    /dev/null once the reader has gone: Blender's own messages at exit could abort it there)."""
    sys.stdout.flush()
    if relay.real_stderr is not None:
        sys.stderr.flush()
        os.dup2(relay.real_stderr, 2)
        os.close(relay.real_stderr)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # this process's last end of the relay's pipe: the relay reads to the end
    os.close(devnull)
    try:
        reader_gone = relay.wait(60) != 0
    except subprocess.TimeoutExpired:  # a reader that does not read (a paused pager): it goes on alone
        reader_gone = True
    if not reader_gone:
        os.dup2(relay.real_stdout, 1)
    elif relay.real_stderr is not None:  # the same closed pipe: whatever exits print goes nowhere
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
    os.close(relay.real_stdout)


def main(argv=None):
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    if argv is None:
        from _lapis import in_blender_binary, script_args

        argv = script_args()
        if not argv and in_blender_binary() and "--" not in sys.argv:
            print("lapis_batch: error: put the script's arguments after '--': blender --background "
                  "--python scripts/lapis_batch.py -- INPUT ... (see -- --help)", file=sys.stderr, flush=True)
            return EXIT_USAGE
    signal.signal(signal.SIGTERM, _stop_on)
    signal.signal(signal.SIGINT, _stop_on)  # (as Python's own, but held off by _signals_held too)
    global _report
    worker = argv[:1] == [WORKER_FLAG] and len(argv) == 2
    report_path = None if worker else _report_path(argv)
    code = EXIT_FAILED
    try:
        if worker:
            return worker_main(argv[1])
        if report_path:
            _check_report_path(report_path)  # (before any work: not found out after the outputs)
            _report = {"warnings": [], "errors": [], "inputs": []}
        plan = parse_args(argv)
        if report_path:  # (a killed run must not leave an earlier run's report, saying exit code 0)
            _report["planned"] = [inp.path for inp in plan.inputs]
            try:
                write_report(report_path, None, "running")
            except OSError as error:
                raise BatchError(f"cannot write the report {report_path}: {error.strerror or error}") from None
        code = run(plan)
    except SystemExit as done:  # --help
        code = done.code if isinstance(done.code, int) else EXIT_OK
    except BatchError as error:
        _stderr_line(f"lapis_batch: error: {error}")
        code = error.code
    except KeyboardInterrupt:
        n = len(_files_written)
        done = f"; {_plural(n, 'file')} of the finished work {'was' if n == 1 else 'were'}" if n else ""
        stopped = "terminated" if _signalled == signal.SIGTERM else "interrupted"
        _stderr_line(f"lapis_batch: {stopped} (nothing of the unfinished work was written{done})")
        code = 128 + signal.SIGTERM if _signalled == signal.SIGTERM else 130
    except Exception as error:  # a bug: still one line, unless asked for the traceback
        if os.environ.get("LAPIS_DEBUG"):
            raise
        _stderr_line(f"lapis_batch: internal error: {type(error).__name__}: {error} "
                     "(set LAPIS_DEBUG=1 for the traceback)")
        code = EXIT_FAILED
    if report_path and _report is not None:
        try:
            write_report(report_path, code)
        except OSError as error:
            print(f"lapis_batch: error: cannot write the report {report_path}: {error.strerror or error}",
                  file=sys.stderr, flush=True)
            code = code or EXIT_FAILED
    return code


if __name__ == "__main__":
    relay = None if WORKER_FLAG in sys.argv else _relay_stdout()  # (a worker writes to its parent's)
    code = main()
    # The run is over (its report written): a signal now would only turn its exit code into -15 or a
    # traceback. Ignored, not blocked: a mask holds this thread only, and inside a Blender binary its
    # own threads, started before the script, would take the signal to Python's handler.
    for signum in _HELD_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    sys.stdout.flush()
    sys.stderr.flush()
    if relay is not None:
        _end_relay(relay)
    if code:
        sys.exit(code)

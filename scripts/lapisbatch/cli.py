"""The command line: its parser and --help text, and :func:`parse_args`, which turns it into a
:class:`Plan` (what to read, which steps, what to write where) or a usage error."""

import argparse
import os

from .common import EXIT_USAGE, INPUT_FORMATS, OUTPUT_FORMATS, VALUE_FORMATS, BatchError
from .inputs import expand_inputs
from .steps import Step, parse_step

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
      range_mode  percentile | manual           color range (default percentile)
      percentile  0..49                         percent clamped at each end (default 5)
      range_min, range_max                      color range for range_mode=manual (min <= max;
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
                  | principal_curvature_min (min, k2)   the color map (default shape_index)
      area        voronoi | barycentric         (default voronoi)
      range_mode, percentile, range_min, range_max, use_evaluated   as for curvature
  smooth[:METHOD][,key=value...]    mesh.lapis_smooth
      method      uniform | cotan | taubin | implicit
                                                (default uniform; cotan = Laplace-Beltrami;
                                                taubin = lambda|mu, no shrinkage; implicit =
                                                backward Euler Laplace-Beltrami)
      iterations  0..100000                     (default 10; implicit: solver steps)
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
      Enhance and Repair (README figure 7) as one step: ROUNDS x (enhance, then
      uniform smoothing that repairs flipped triangles); a round that cannot be
      repaired is undone and the step stops there (Blender prints a warning).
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
  as a float vertex property and the last color map as red/green/blue/alpha; OBJ
  files carry the color map as vertex colors.  PLY, .npy and .csv keep the float32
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
  temporary files and renamed into place only when every input and step succeeded;
  a rename that fails then (a folder made read-only) takes back those before it and
  puts back the files they replaced: "cannot write X: ...; no output was changed".
  Until the last rename, each replaced file is kept as .NAME.lapis-kept-TAG-PID-K.EXT;
  one that cannot be put back (or that a run killed between its renames left) is
  never removed by any run: the error, or the next run that writes to its folder,
  names it and the mv command that puts it back (a --jobs run's parent tells those a
  worker killed mid-commit left in the input's error).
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
  the one-line error (an input a worker had not started when a signal stopped that
  worker is "not run"); each failure is also one line on stderr, which names the
  files an earlier run left in the output folder under the failed input's name
  (they are not removed).  Hidden temporary files (.NAME.lapis-tmp-TAG-PID-K.EXT,
  NAME cut short where the whole would be too long for the folder) of a run that
  was killed, its outputs' and its --report's, are removed by the next run on the
  same machine (and in the same container) that writes to their folder, and a
  killed --jobs run's folder in the temporary folder ($TMPDIR/lapis-batch-TAG-PID-*)
  by the next --jobs run.
  A closed stdout (| head) stops the progress lines, not the run.

exit codes:
  0  success (every input)
  1  an input is missing, unreadable or has no mesh, an operator refused a mesh
     (for example empty, no faces, NaN coordinates), or an output failed (also a
     PLY or OBJ that Blender's exporter left short, as on a full disk); with
     --keep-going / --jobs: at least one input failed or was not run (the others
     were written). Also an input whose output file another input of the run writes.
     OBJ, PLY and STL files are checked for NaN and infinite coordinates before
     Blender imports them (it would read them as 0)
  2  usage error: unknown option, step, parameter or value (nothing was done)
  143, 130  stopped by SIGTERM ("terminated") or Ctrl-C ("interrupted"): nothing of the
     unfinished work was written (with --keep-going / --jobs the finished inputs' files
     were). A signal that arrives while Blender starts, or while an input's outputs are
     renamed into place, takes effect once that is done: it never leaves half of them
     renamed (a rename that fails meanwhile is reported, and the exit code is still 143
     or 130). A second Ctrl-C while a run stops waits until it has stopped its --jobs
     workers and removed its temporary files and folders.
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
                             "listed: 'not run' or 'interrupted' if the run stopped first, 'not run' if a "
                             "signal stopped its --jobs worker before it started it), and every "
                             "warning and error line (written whatever the outcome, usage errors "
                             "included; it must be a .json file, so that it cannot replace a mesh). "
                             "As the run starts, a stub with status 'running' and exit_code null "
                             "replaces an earlier report: a killed run (SIGKILL) leaves that, the "
                             "finished one has status 'finished'")
    return parser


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

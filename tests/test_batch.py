"""scripts/lapis_batch.py: step syntax, the pipeline, every error path, one end-to-end run per input format.

Parsing runs in-process (the script imports bpy only in ``run``). Everything that needs
Blender runs the script in a subprocess with this same interpreter (``sys.executable``),
so the file tests whichever bpy the suite runs under; it skips cleanly without bpy.
"""

import errno
import functools
import glob
import importlib.util
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(REPO_ROOT, "scripts", "lapis_batch.py")
sys.path.insert(0, os.path.join(REPO_ROOT, "scripts"))
sys.path.insert(0, REPO_ROOT)

from addon.core.primitives import torus, torus_curvature  # noqa: E402  (plain numpy)

import lapis_batch  # noqa: E402  (the entry point; the code is in the package batch beside it)
import lapisbatch.blender_output  # noqa: E402
import lapisbatch.common  # noqa: E402
import lapisbatch.inputs  # noqa: E402
import lapisbatch.jobs  # noqa: E402
import lapisbatch.main  # noqa: E402
import lapisbatch.outputs  # noqa: E402
import lapisbatch.report  # noqa: E402
import lapisbatch.runs  # noqa: E402
import lapisbatch.session  # noqa: E402
import lapisbatch.signals  # noqa: E402
import lapisbatch.steps  # noqa: E402
from lapisbatch.cli import parse_args  # noqa: E402
from lapisbatch.common import EXIT_FAILED, EXIT_USAGE, BatchError  # noqa: E402
from lapisbatch.inputs import Input, expand_inputs  # noqa: E402
from lapisbatch.steps import parse_step, resolve_steps  # noqa: E402

HAVE_BPY = importlib.util.find_spec("bpy") is not None
needs_bpy = pytest.mark.skipif(not HAVE_BPY, reason="bpy is not installed")


# --------------------------------------------------------------------------- helpers

def run_batch(*args, cwd=None, env=None):
    proc = subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300, env=None if env is None else dict(os.environ, **env))
    return proc


def assert_failed(proc, code, *fragments):
    """Exit code, one line on stderr naming the problem, no traceback."""
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("lapis_batch: error: "), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    assert "Traceback" not in proc.stderr + proc.stdout


def make_fixture(script, *args):
    """Run a fixture-building ``script`` (bpy code) with ``args`` in a fresh Python."""
    made = subprocess.run([sys.executable, "-c", script, *map(str, args)], capture_output=True, text=True,
                          timeout=300)
    assert made.returncode == 0, made.stderr


def no_files(folder):
    """Nothing was written: the folder is absent or empty (no output, no temporary file)."""
    return not os.path.exists(folder) or os.listdir(folder) == []


def sphere(radius=2.0, n_u=24, n_v=12):
    """A closed UV sphere: (V (n,3), triangles (m,3))."""
    verts = [(0.0, 0.0, radius)]
    for i in range(1, n_v):
        theta = np.pi * i / n_v
        for j in range(n_u):
            phi = 2 * np.pi * j / n_u
            verts.append((radius * np.sin(theta) * np.cos(phi), radius * np.sin(theta) * np.sin(phi),
                          radius * np.cos(theta)))
    verts.append((0.0, 0.0, -radius))
    south = len(verts) - 1
    tris = []
    for j in range(n_u):
        tris.append((0, 1 + j, 1 + (j + 1) % n_u))
    for i in range(n_v - 2):
        for j in range(n_u):
            a, b = 1 + i * n_u + j, 1 + i * n_u + (j + 1) % n_u
            c, d = a + n_u, b + n_u
            tris += [(a, c, d), (a, d, b)]
    base = 1 + (n_v - 2) * n_u
    for j in range(n_u):
        tris.append((base + j, south, base + (j + 1) % n_u))
    return np.array(verts), np.array(tris)


def write_obj(path, V, F):
    with open(path, "w") as f:
        f.writelines(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V)
        f.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F)


def write_ply_ascii(path, V, F):
    with open(path, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
                f"property float z\nelement face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
        f.writelines(f"{x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V)
        f.writelines(f"3 {a} {b} {c}\n" for a, b, c in F)


def write_stl(path, V, F):
    with open(path, "wb") as f:
        f.write(b"\0" * 80 + struct.pack("<I", len(F)))
        for tri in F:
            f.write(struct.pack("<12fH", 0, 0, 0, *V[tri].reshape(-1), 0))


def write_ply_binary(path, V, F, endian="<", before=()):
    """A binary PLY; ``before``: (name, rows) elements of one float property ahead of the vertices."""
    kind = {"<": "little", ">": "big"}[endian]
    with open(path, "wb") as f:
        f.write(f"ply\nformat binary_{kind}_endian 1.0\ncomment made by test_batch\n".encode())
        for name, rows in before:
            f.write(f"element {name} {len(rows)}\nproperty double value\n".encode())
        f.write(f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
                f"property uchar flags\nelement face {len(F)}\nproperty list uchar int vertex_indices\n"
                "end_header\n".encode())
        for _, rows in before:
            f.write(np.asarray(rows, dtype=endian + "f8").tobytes())
        table = np.zeros(len(V), dtype=[("xyz", endian + "f4", 3), ("flags", "u1")])
        table["xyz"] = V
        f.write(table.tobytes())
        faces = np.zeros(len(F), dtype=[("n", "u1"), ("corners", endian + "i4", 3)])
        faces["n"], faces["corners"] = 3, F
        f.write(faces.tobytes())


def write_stl_ascii(path, V, F):
    with open(path, "w") as f:
        f.write("solid test\n")
        for tri in F:
            f.write("  facet normal 0 0 0\n    outer loop\n")
            f.writelines(f"      vertex {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V[tri])
            f.write("    endloop\n  endfacet\n")
        f.write("endsolid test\n")


def read_ply(path):
    """Vertex table of a binary little-endian PLY (as Blender writes it): (names, structured array)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert "format binary_little_endian 1.0" in header
    n, fields, in_vertex = 0, [], False
    for line in header:
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            n, in_vertex = int(words[2]), True
        elif words[:1] == ["element"]:
            in_vertex = False
        elif words[:1] == ["property"] and in_vertex:
            fields.append((words[2], {"float": "<f4", "uchar": "u1", "double": "<f8"}[words[1]]))
    return np.frombuffer(data, dtype=np.dtype(fields), count=n, offset=end)


BLEND_FIXTURES = textwrap.dedent("""
    import math, sys
    import bpy
    folder = sys.argv[1]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=2.0)
    ball = bpy.context.object
    ball.name = "Ball"
    top = ball.vertex_groups.new(name="Top")
    top.add([v.index for v in ball.data.vertices if v.co.z > 0.5], 1.0, "REPLACE")
    bpy.ops.mesh.primitive_cube_add(location=(5.0, 0.0, 0.0))
    bpy.context.object.name = "Box"
    bpy.context.object.vertex_groups.new(name="Top")  # empty: the box stays put
    bpy.context.object.hide_set(True)
    bpy.ops.object.camera_add()
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/scene.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.object.camera_add()
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/camera_only.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
    bpy.context.object.data.vertices[0].co = (math.nan, 0.0, 0.0)
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/nan.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=2.0)
    displace = bpy.context.object.modifiers.new("Displace", "DISPLACE")  # no texture: +1 along the normal
    displace.strength = 2.0
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/displaced.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0)
    big = bpy.context.object
    big.name = "Big"
    twin = big.copy()  # shares Big's mesh, at scale 1
    twin.name = "Twin"
    bpy.context.scene.collection.objects.link(twin)
    bpy.ops.object.empty_add(location=(10.0, 0.0, 0.0))
    holder = bpy.context.object
    holder.scale = (3.0, 3.0, 3.0)
    holder.rotation_euler = (0.0, 0.0, 0.5)
    big.parent = holder  # world scale 3, from its parent
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/scaled.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for name, x in (("Ball A", 0.0), ("Ball_A", 3.0), ("ball_a", 6.0)):  # one file name after _safe
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, location=(x, 0.0, 0.0))
        bpy.context.object.name = name
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/names.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0)
    bpy.context.object.name = "Shown"
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0, location=(4.0, 0.0, 0.0))
    away = bpy.context.object
    away.name = "InHiddenCollection"
    collection = bpy.data.collections.new("Hidden")
    bpy.context.scene.collection.children.link(collection)
    for owner in list(away.users_collection):
        owner.objects.unlink(away)
    collection.objects.link(away)
    bpy.context.view_layer.layer_collection.children["Hidden"].hide_viewport = True  # its eye icon
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/collections.blend")
""")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Small inputs in every format, and broken ones, in one folder."""
    folder = tmp_path_factory.mktemp("inputs")
    V, F = sphere()
    write_obj(folder / "ball.obj", V, F)
    write_ply_ascii(folder / "ball.ply", V, F)
    write_stl(folder / "ball.stl", V, F)
    (folder / "loose.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\nl 2 3\n")  # (each vertex on an edge)
    (folder / "nothing.obj").write_text("# no geometry\n")
    (folder / "garbage.ply").write_bytes(b"not a ply file\n" + bytes(range(256)))
    (folder / "zero.stl").write_bytes(b"\0" * 80 + struct.pack("<I", 0))
    (folder / "mesh.xyz").write_text("1 2 3\n")
    Vt, Ft = torus(48, 24, 2.0, 0.7)
    write_ply_ascii(folder / "torus.ply", Vt, Ft)
    noisy = V * (1 + 0.03 * np.random.default_rng(7).standard_normal((len(V), 1)))
    write_ply_ascii(folder / "noisy.ply", noisy.astype(np.float32).astype(np.float64), F)  # exact in float32
    if HAVE_BPY:
        proc = subprocess.run([sys.executable, "-c", BLEND_FIXTURES, str(folder)], capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
    return folder


# --------------------------------------------------------------------------- step syntax (no bpy)

@pytest.mark.parametrize("text, name, params", [
    ("curvature", "curvature", {}),
    ("curvature:gaussian", "curvature", {"kind": "GAUSSIAN"}),
    ("curvature:uniform", "curvature", {"kind": "UNIFORM_MEAN"}),
    ("curvature:kind=MEAN,area=voronoi,signed=1", "curvature",
     {"kind": "MEAN", "area": "VORONOI", "signed": True}),
    ("Curvature:Kind=Mean, range_mode=manual, range_min=-1, range_max=2.5", "curvature",
     {"kind": "MEAN", "range_mode": "MANUAL", "range_min": -1.0, "range_max": 2.5}),
    ("curvature:percentile=2", "curvature", {"percentile": 2.0}),
    ("smooth", "smooth", {}),
    ("smooth:uniform,iterations=3", "smooth", {"method": "UNIFORM", "iterations": 3}),
    ("smooth:method=laplace-beltrami,step=0.25", "smooth", {"method": "COTAN", "step": 0.25}),
    ("enhance:method=COTAN,iterations=10,alpha=2", "enhance",
     {"method": "COTAN", "iterations": 10, "alpha": 2.0}),
    ("enhance:uniform,alpha=1.5", "enhance", {"method": "UNIFORM", "alpha": 1.5}),
    ("smooth:vertex_group=Top Half,invert_vertex_group=yes", "smooth",
     {"vertex_group": "Top Half", "invert_vertex_group": True}),
    ("curvature:mean,use_evaluated=1", "curvature", {"kind": "MEAN", "use_evaluated": True}),
    ("principal", "principal", {}),
    ("principal:curvedness,area=barycentric", "principal", {"display": "curvedness", "area": "BARYCENTRIC"}),
    ("principal:display=k1,use_evaluated=yes,percentile=2", "principal",
     {"display": "principal_curvature_max", "use_evaluated": True, "percentile": 2.0}),
    ("repair", "enhance_repair", {}),
    ("enhance_repair:uniform,rounds=3,alpha=1.5,repair_iterations=4,max_extra_repair=0", "enhance_repair",
     {"method": "UNIFORM", "rounds": 3, "alpha": 1.5, "repair_iterations": 4, "max_extra_repair": 0}),
    ("save:smoothed", "save", {"label": "smoothed"}),
    ("reload", "reload", {}),
    # The help's "enhance[:METHOD][,key=value...]" without a METHOD:
    ("enhance,alpha=2", "enhance", {"alpha": 2.0}),
    ("smooth,iterations=2", "smooth", {"iterations": 2}),
    ("curvature,signed=1", "curvature", {"signed": True}),
    ("save,label=smoothed", "save", {"label": "smoothed"}),
])
def test_parse_step(text, name, params):
    step = parse_step(text)
    assert (step.name, step.params, step.deferred) == (name, params, {})
    assert type(step.params.get("iterations", 0)) is int


@pytest.mark.parametrize("text, fragment", [
    ("sharpen", "unknown step 'sharpen'"),
    ("smooth:iterations=-1", "iterations='-1' should be"),
    ("smooth:iterations=2.5", "should be an integer"),
    ("smooth:step=1.5", "step='1.5' should be a number from 0.0 to 1.0"),
    ("curvature:signed=maybe", "should be 0 or 1"),
    ("curvature:percentile=nan", "percentile"),
    ("enhance:alpha=3,alpha=4", "given twice"),
    ("repair:rounds=0", "rounds='0' should be a number from 1 to 100"),
    ("principal:use_evaluated=2", "should be 0 or 1"),
    ("save", "save needs a label"),
    ("save:a/b", "letters, digits"),
    ("reload:now", "unknown parameter"),
])
def test_parse_step_errors(text, fragment):
    with pytest.raises(ValueError, match=None) as error:
        parse_step(text)
    assert fragment in str(error.value)


# Keys and enum values the table does not know are looked up in the operator's RNA once Blender is
# loaded (before any input is read): typos are usage errors then, new operator options just work.
@needs_bpy
@pytest.mark.parametrize("text, fragment", [
    ("smooth:uniform,iters=3", "unknown parameter 'iters' for step 'smooth'"),
    ("smooth:bilateral", "method='bilateral' should be one of uniform, cotan"),
    ("curvature:kind=principal", "kind='principal'"),
    ("principal:display=gauss", "display='gauss' should be one of principal_curvature_max"),
    ("repair:rounds=2,alpha=2,flips=0", "unknown parameter 'flips' for step 'enhance_repair'"),
])
def test_unknown_parameters_are_usage_errors_from_the_operator_rna(text, fragment):
    import bpy
    from _lapis import ensure_lapis

    ensure_lapis()
    step = parse_step(text)
    assert step.deferred
    with pytest.raises(BatchError) as error:
        resolve_steps([step], bpy)
    assert error.value.code == EXIT_USAGE and fragment in str(error.value)


@needs_bpy
def test_new_operator_options_are_picked_up_from_the_rna(monkeypatch):
    """What the table does not list (here: COTAN and 'step' hidden from it, as a new smoothing method
    or property would be) is converted with the operator's own enum items and ranges."""
    import bpy
    from _lapis import ensure_lapis

    ensure_lapis()
    operator, bare, spec = lapisbatch.steps.STEPS["smooth"]
    narrow = dict(spec, method=lapisbatch.steps._enum("UNIFORM"))
    del narrow["step"]
    monkeypatch.setitem(lapisbatch.steps.STEPS, "smooth", (operator, bare, narrow))
    step = parse_step("smooth:cotan,step=0.25,iterations=3")
    assert (step.params, step.deferred) == ({"iterations": 3}, {"method": "cotan", "step": "0.25"})
    resolve_steps([step], bpy)
    assert (step.params, step.deferred) == ({"iterations": 3, "method": "COTAN", "step": 0.25}, {})
    with pytest.raises(BatchError, match="step='2' should be a number from 0.0 to 1.0"):
        resolve_steps([parse_step("smooth:step=2")], bpy)


def test_figure7_is_one_command_in_order():
    plan = parse_args(["max.obj", "--step", "enhance", "--step", "smooth:uniform,iterations=3",
                       "--step", "enhance"])
    assert [(s.name, s.params) for s in plan.steps] == [
        ("enhance", {}), ("smooth", {"method": "UNIFORM", "iterations": 3}), ("enhance", {})]
    assert [s.describe() for s in plan.steps] == [
        "enhance method=COTAN iterations=10 alpha=2",
        "smooth method=UNIFORM iterations=3 step=0.5",
        "enhance method=COTAN iterations=10 alpha=2"]
    assert (plan.out_dir, plan.out_file, plan.formats, plan.values) == ("out", None, ["ply"], [])
    assert (plan.jobs, plan.keep_going, plan.independent) == (1, False, False)
    assert parse_args(["a.obj", "--keep-going"]).independent
    assert parse_args(["a.obj", "-j", "2"]).independent and parse_args(["a.obj", "--jobs", "0"]).jobs >= 1


def test_parse_outputs():
    plan = parse_args(["a.obj", "b.ply", "-o", "res", "-f", "ply,obj", "--format", "blend,ply",
                       "--values", "npy", "--values", "csv,npy"])
    assert (plan.out_dir, plan.out_file, plan.formats, plan.values) == ("res", None, ["ply", "obj", "blend"],
                                                                        ["npy", "csv"])
    plan = parse_args(["a.obj", "--out", "res/x.OBJ"])
    assert (plan.out_dir, plan.out_file, plan.formats) == ("res", "res/x.OBJ", ["obj"])
    assert plan.base_name("a.obj") == "x"


@pytest.mark.parametrize("argv, fragment", [
    ([], "the following arguments are required: INPUT"),
    (["a.obj", "--bogus"], "unrecognized arguments: --bogus"),
    (["a.obj", "--step", "sharpen"], "unknown step 'sharpen'"),
    (["a.obj", "--format", "fbx"], "unknown format 'fbx'"),
    (["a.obj", "--values", "json"], "unknown value format 'json'"),
    (["a.obj", "b.obj", "--out", "x.ply"], "names one file but there are 2 inputs"),
    (["a.obj", "--out", "x.ply", "--format", "obj"], "is a .ply file but --format asks for obj"),
    (["a.obj", "--out", "x.stl"], "cannot write .stl"),
    (["a.obj", "--step", "save:x", "--step", "save:x"], "save label 'x' used twice"),
    (["a.obj", "--jobs", "-1"], "--jobs: '-1' should be a number of processes"),
    (["a.obj", "--jobs", "many"], "--jobs: 'many' should be"),
])
def test_parse_args_errors(argv, fragment):
    with pytest.raises(BatchError) as error:
        parse_args(argv)
    assert error.value.code == EXIT_USAGE
    assert fragment in str(error.value)


def test_inputs_that_would_write_the_same_names(tmp_path):
    for rel in ("a/m.obj", "b/m.ply", "good.obj"):
        (tmp_path / rel).parent.mkdir(exist_ok=True)
        (tmp_path / rel).write_text("x")
    with pytest.raises(BatchError, match="would both write 'm.*'") as error:
        parse_args([str(tmp_path / "a" / "m.obj"), str(tmp_path / "b" / "m.ply")])
    assert error.value.code == EXIT_USAGE
    # An input with a problem writes nothing: its problem is reported, not a clash with its namesake.
    plan = parse_args([str(tmp_path / "good.obj"), str(tmp_path / "good.ply")])
    assert [i.problem for i in plan.inputs] == [None, f"{tmp_path / 'good.ply'}: no such file"]


def test_a_missing_file_is_reported_as_missing_not_as_a_name_clash(tmp_path, inputs):
    (tmp_path / "good.obj").write_text((inputs / "ball.obj").read_text())
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "good.obj", tmp_path / "good.ply", "--out", out, "--step", "curvature")
    assert_failed(proc, EXIT_FAILED, f"{tmp_path / 'good.ply'}: no such file")
    assert no_files(out)


def test_an_input_named_like_an_option_is_named_in_the_error(tmp_path, monkeypatch):
    """``python lapis_batch.py -- -x.obj``: the leading "--" is the separator, dropped."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "-x.obj").write_text("v 0 0 0\n")
    with pytest.raises(BatchError, match=r"\(-x\.obj is a file: name it \./-x\.obj, or put it after a '--' that "
                                         r"follows the options; see --help\)$") as error:
        parse_args(["-x.obj", "--out", "o"])
    assert error.value.code == EXIT_USAGE
    assert [inp.path for inp in parse_args(["./-x.obj", "--out", "o"]).inputs] == ["./-x.obj"]
    assert [inp.path for inp in parse_args(["--out", "o", "--", "-x.obj"]).inputs] == ["-x.obj"]


def test_inputs_may_come_after_options():
    plan = parse_args(["--out", "o", "good.obj", "--step", "smooth", "other.obj", "-k", "third.ply"])
    assert [i.path for i in plan.inputs] == ["good.obj", "other.obj", "third.ply"]
    assert ([s.name for s in plan.steps], plan.out_dir, plan.keep_going) == (["smooth"], "o", True)
    # After "--" every argument is an input, also one that looks like an option.
    plan = parse_args(["a.obj", "--step", "smooth", "--", "-b.obj", "--out"])
    assert [i.path for i in plan.inputs] == ["a.obj", "-b.obj", "--out"] and plan.out_dir == "out"
    assert plan.inputs[1].problem == "-b.obj: no such file"
    with pytest.raises(BatchError, match="the following arguments are required: INPUT"):
        parse_args(["--step", "smooth"])
    with pytest.raises(BatchError, match="unrecognized arguments: --bogus"):
        parse_args(["a.obj", "--bogus", "b.obj"])


def test_jobs_0_keeps_going_on_one_cpu_too(monkeypatch):
    """--jobs 0 is "one per CPU" and each input on its own, also where that is one CPU (it was all
    or nothing there, as the count alone said); the count is the CPUs this process may use."""
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    monkeypatch.setattr(os, "process_cpu_count", lambda: 1, raising=False)
    plan = parse_args(["a.obj", "b.obj", "--jobs", "0"])
    assert (plan.jobs, plan.independent) == (1, True)
    assert not parse_args(["a.obj", "b.obj", "--jobs", "1"]).independent
    # A CPU set of 3 on a machine of 64 (taskset, a container): 3 workers, not 64.
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {4, 5, 6}, raising=False)
    monkeypatch.delattr(os, "process_cpu_count", raising=False)  # (Python 3.13 has it; 3.11 does not)
    assert parse_args(["a.obj", "--jobs", "0"]).jobs == 3


def test_folders_and_globs_leave_out_the_output_folder_below_them(tmp_path, monkeypatch):
    for rel in ("a.obj", "sub/b.ply", "out/a.ply", "out/sub/b.ply", "res/c.ply"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x")
    monkeypatch.chdir(tmp_path)
    paths = lambda plan: [i.path for i in plan.inputs]  # noqa: E731
    plan = parse_args([".", "-r"])  # the default --out ./out, as a second run finds it
    assert paths(plan) == ["./a.obj", "./res/c.ply", "./sub/b.ply"]
    assert plan.skipped == ["./out/a.ply", "./out/sub/b.ply"]
    assert paths(parse_args(["**/*.ply"])) == ["res/c.ply", "sub/b.ply"]
    assert paths(parse_args(["**/*.ply", "--out", str(tmp_path / "res")])) == ["out/a.ply", "out/sub/b.ply",
                                                                              "sub/b.ply"]
    [only] = parse_args(["out", "-r", "--out", "out/sub"]).inputs
    assert only.problem is None and only.path == "out/a.ply"
    # Named files are read wherever they are. An output folder that is the folder itself (or above
    # it) holds no earlier run's outputs of it: its files are inputs (and an output that would
    # overwrite one is refused, see below).
    assert paths(parse_args(["out/a.ply", "-o", "elsewhere"])) == ["out/a.ply"]
    assert paths(parse_args(["res", "--out", "res", "--format", "obj"])) == ["res/c.ply"]
    assert paths(parse_args(["out/sub", "--out", "out"])) == ["out/sub/b.ply"]
    # Nothing else there: the problem says what was left out.
    (tmp_path / "out" / "sub" / "b.ply").unlink()
    (tmp_path / "out" / "a.ply").rename(tmp_path / "out" / "sub" / "a.ply")
    [folder] = parse_args(["out", "-r", "--out", "out/sub"]).inputs
    assert folder.problem == ("out: no mesh files (.obj .ply .stl .blend) in the folder or its subfolders; 1 in "
                              "the output folder out/sub were left out (an earlier run's outputs): name them to "
                              "read them")
    [pattern] = parse_args(["out/**/*.ply", "--out", "out/sub"]).inputs
    assert pattern.problem == ("out/**/*.ply: no mesh file matches except 1 in the output folder out/sub (an "
                               "earlier run's outputs): name them to read them")


@pytest.mark.parametrize("argv, victim", [
    (["{d}", "--out", "{d}"], "{d}/a.ply"),                                     # the folder itself
    (["{d}/a.ply", "--out", "{d}/a.ply"], "{d}/a.ply"),                          # --out FILE
    (["{d}/b.obj", "--out", "{d}", "--step", "smooth", "--format", "ply,obj"], "{d}/b.obj"),
    (["{d}/b.obj", "{d}/b.x.ply", "--out", "{d}", "--step", "smooth", "--step", "save:x"],
     "{d}/b.x.ply"),                                                             # b.obj's save:x
    (["{d}/b.obj", "--out", "{d}/b.obj.ply"], None),                             # not the input itself
])
def test_an_output_that_would_overwrite_an_input_is_refused(tmp_path, argv, victim):
    for name in ("a.ply", "b.obj", "b.x.ply"):
        (tmp_path / name).write_text("x")
    argv = [a.format(d=tmp_path) for a in argv]
    if victim is None:
        assert parse_args(argv).out_file == str(tmp_path / "b.obj.ply")
        return
    with pytest.raises(BatchError) as error:
        parse_args(argv)
    assert error.value.code == EXIT_USAGE
    assert f"would overwrite the input {victim.format(d=tmp_path)}" in str(error.value)
    assert "give another --out" in str(error.value)


def test_main_usage_error_in_process(capsys, tmp_path):
    assert lapis_batch.main(["x.obj", "--step", "blur", "--out", str(tmp_path / "o")]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lapis_batch: error: --step: unknown step 'blur'")
    assert no_files(tmp_path / "o")


@pytest.mark.parametrize("argv, inside_blender, expected", [
    (["blender", "--background", "--python", "lapis_batch.py", "--", "a.obj", "-q"], True, ["a.obj", "-q"]),
    (["blender", "--background", "--python", "lapis_batch.py"], True, []),
    (["lapis_batch.py", "a.obj", "--", "b.obj"], False, ["a.obj", "--", "b.obj"]),  # argparse's "--"
    (["lapis_batch.py", "--", "a.obj"], False, ["a.obj"]),
])
def test_script_arguments_inside_blender_and_under_python(monkeypatch, argv, inside_blender, expected):
    import types

    import _lapis

    fake = types.SimpleNamespace(app=types.SimpleNamespace(binary_path="/opt/blender/blender" if inside_blender else ""))
    monkeypatch.setitem(sys.modules, "bpy", fake)
    monkeypatch.setattr(sys, "argv", argv)
    assert _lapis.script_args() == expected


@pytest.mark.parametrize("args, code", [(["--help"], 0), ([], 2)])
def test_run_tests_in_blender_under_plain_python_says_where_it_runs(args, code):
    """It runs the suite inside a Blender binary: under plain Python, --help ran all the tests."""
    proc = subprocess.run([sys.executable, os.path.join(REPO_ROOT, "scripts", "run_tests_in_blender.py"), *args],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == code, (proc.stdout, proc.stderr)
    text = proc.stdout if code == 0 else proc.stderr
    assert text.startswith("usage: blender --background --python scripts/run_tests_in_blender.py -- [PYTEST ARGS]")
    assert "passed" not in proc.stdout


def test_inside_blender_without_the_separator_says_where_the_arguments_go(monkeypatch, capsys):
    import types

    monkeypatch.setitem(sys.modules, "bpy", types.SimpleNamespace(app=types.SimpleNamespace(binary_path="/b/blender")))
    monkeypatch.setattr(sys, "argv", ["blender", "-b", "--python", "scripts/lapis_batch.py"])
    assert lapis_batch.main() == EXIT_USAGE
    assert "put the script's arguments after '--'" in capsys.readouterr().err


def test_help_documents_steps_examples_and_exit_codes(capsys):
    assert lapis_batch.main(["--help"]) == 0
    text = capsys.readouterr().out
    for fragment in ("curvature[:KIND]", "smooth[:METHOD]", "enhance[:METHOD]", "save:LABEL", "reload",
                     "principal[:DISPLAY]", "enhance_repair[:METHOD]", "use_evaluated", "--jobs N", "--recursive",
                     "--keep-going", "all or nothing, or each input on its own:", "summary table", "glob",
                     "exit codes:", "examples:", "--step enhance --step smooth:uniform,iterations=2 --step enhance",
                     "--step repair:rounds=3,alpha=2,repair_iterations=2",
                     "blender --background --python scripts/lapis_batch.py --"):
        assert fragment in text


@needs_bpy
def test_steps_match_the_operators():
    """The script's parameter table is the operators' own properties, enum items and ranges;
    options the table does not list yet (new enum items or properties) only warn: the script
    takes them from the operator's RNA at run time."""
    import bpy
    from _lapis import ensure_lapis

    ensure_lapis()
    for name, (operator, _, spec) in lapisbatch.steps.STEPS.items():
        if operator is None:
            continue
        props = lapisbatch.steps.operator_properties(bpy, operator)
        assert set(spec) <= set(props), name  # every script parameter is an operator property
        unexposed = sorted(set(props) - set(spec))
        if unexposed:  # new operator options: usable as key=value, but without aliases or --help
            warnings.warn(f"lapis_batch step '{name}' does not list {', '.join(unexposed)} (taken from the RNA)")
        for key, convert in spec.items():
            prop = props[key]
            if prop.type == "ENUM":
                items = {item.identifier for item in prop.enum_items}
                assert set(convert.choices.values()) <= items, (name, key)
                if items - set(convert.choices.values()):
                    warnings.warn(f"lapis_batch step '{name}': {key} items {sorted(items - set(convert.choices.values()))} "
                                  "come from the RNA")
            if prop.type in ("INT", "FLOAT") and prop.hard_max < 1e30:
                # Blender keeps float limits as float32: compare the decimals they were written as.
                shown = (lambda x: str(np.float32(x))) if prop.type == "FLOAT" else str
                convert(shown(prop.hard_min)), convert(shown(prop.hard_max))
                for outside in (prop.hard_min - 1, prop.hard_max + 1):
                    with pytest.raises(ValueError):
                        convert(str(outside))
            if prop.type in ("INT", "FLOAT", "BOOLEAN", "ENUM") and key in lapisbatch.steps.STEP_DEFAULTS[name]:
                assert lapisbatch.steps.STEP_DEFAULTS[name][key] == prop.default, (name, key)
    assert set(lapisbatch.common.CURVATURE_ATTRIBUTES.values()) == {
        "mean_curvature_uniform", "mean_curvature", "gaussian_curvature"}
    display = lapisbatch.steps.operator_properties(bpy, "lapis_principal_curvatures")["display"]
    assert {item.identifier for item in display.enum_items} == set(lapisbatch.common.PRINCIPAL_ATTRIBUTES)


# --------------------------------------------------------------------------- many inputs (no bpy)

def test_expand_inputs_files_folders_and_globs(tmp_path):
    for rel in ("a.obj", "b.PLY", "notes.txt", ".hidden.obj", "sub/c.stl", "sub/deep/d.blend", ".git/e.obj",
                "empty/readme.md"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("x")
    t = str(tmp_path)
    paths = lambda found: [(os.path.relpath(i.path, t), i.subdir, i.problem) for i in found]  # noqa: E731
    assert paths(expand_inputs([t])) == [("a.obj", "", None), ("b.PLY", "", None)]
    assert paths(expand_inputs([t], recursive=True)) == [
        ("a.obj", "", None), ("b.PLY", "", None), ("sub/c.stl", "sub", None), ("sub/deep/d.blend", "sub/deep", None)]
    # globs are expanded by the script: '**' always, subfolders kept under --out, duplicates dropped
    assert paths(expand_inputs([f"{t}/*.obj", f"{t}/a.obj", f"{t}/**/*.stl"])) == [
        ("a.obj", "", None), ("sub/c.stl", "sub", None)]
    assert paths(expand_inputs([f"{t}/s*"])) == [("sub/c.stl", "sub", None)]  # a matched folder: its files
    [empty] = expand_inputs([f"{t}/empty"])
    assert "no mesh files (.obj .ply .stl .blend) in the folder" in empty.problem
    (tmp_path / "nest" / "inner").mkdir(parents=True)
    (tmp_path / "nest" / "inner" / "x.obj").write_text("x")
    [nested] = expand_inputs([f"{t}/nest"])
    assert nested.problem.endswith("its subfolders have some: add --recursive")
    [nothing] = expand_inputs([f"{t}/*.xyz"])
    assert nothing == Input(f"{t}/*.xyz", "", f"{t}/*.xyz: no mesh file matches")
    assert expand_inputs([f"{t}/notes.txt"])[0].problem.endswith("unsupported format '.txt' (use .obj, .ply, .stl, .blend)")
    assert expand_inputs([f"{t}/gone.obj"])[0].problem == f"{t}/gone.obj: no such file"
    # a folder whose files share a stem would overwrite each other: a usage error before any work
    (tmp_path / "a.ply").write_text("x")
    with pytest.raises(BatchError, match="would both write 'a.*'") as error:
        parse_args([t])
    assert error.value.code == EXIT_USAGE
    plan = parse_args([f"{t}/**/*.stl", f"{t}/*.obj", "-o", "res"])
    assert [plan.folder(i) for i in plan.inputs] == [os.path.join("res", "sub"), "res"]


def test_summary_table():
    records = [
        {"input": "scans/a.obj", "status": "ok", "vertices": 34835, "seconds": 1.234,
         "outputs": ["out/a.ply", "out/sub/a.csv"]},
        {"input": "scans/broken.ply", "status": "FAILED", "vertices": None, "seconds": 0.01,
         "outputs": [], "error": "scans/broken.ply: cannot read: PLY Importer: invalid header"},
    ]
    lines = lapisbatch.report.summary_table(records, "out").splitlines()
    assert lines[0] == "lapis: summary of 2 inputs"
    assert lines[1].split() == ["input", "status", "vertices", "time", "outputs", "/", "error"]
    assert lines[2].split() == ["scans/a.obj", "ok", "34,835", "1.23", "s", "a.ply,", "sub/a.csv"]
    assert lines[3].split()[:5] == ["scans/broken.ply", "FAILED", "-", "0.01", "s"]
    assert lines[3].endswith("  cannot read: PLY Importer: invalid header")  # without the input's name again
    assert lines[1].index("status") == lines[2].index(" ok ") + 1 == lines[3].index("FAILED")  # aligned


def test_worker_command_under_the_module_and_in_a_blender_binary(monkeypatch):
    class App:
        binary_path = ""

    class FakeBpy:
        app = App()

    monkeypatch.setitem(sys.modules, "bpy", FakeBpy())
    assert lapisbatch.jobs.worker_command("/tmp/job") == [sys.executable, SCRIPT, "--lapis-worker", "/tmp/job"]
    App.binary_path = "/opt/blender/blender"
    assert lapisbatch.jobs.worker_command("/tmp/job") == [
        "/opt/blender/blender", "--background", "--factory-startup", "--python-exit-code", "1",
        "--python", SCRIPT, "--", "--lapis-worker", "/tmp/job"]


def test_no_module_of_the_batch_package_imports_state_another_rebinds():
    """A global that its module rebinds (``global``), or another module sets (``report._report = ...``),
    keeps its import-time value where it is imported by name: run state is read through its module."""
    import ast

    folder = os.path.join(REPO_ROOT, "scripts", "lapisbatch")
    trees = {name[:-3]: ast.parse(open(os.path.join(folder, name), encoding="utf-8").read())
             for name in os.listdir(folder) if name.endswith(".py")}
    rebound = {module: set() for module in trees}
    for module, tree in trees.items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Global):
                rebound[module].update(node.names)
            elif isinstance(node, (ast.Assign, ast.AugAssign, ast.AnnAssign)):
                for target in node.targets if isinstance(node, ast.Assign) else [node.target]:
                    for part in target.elts if isinstance(target, ast.Tuple) else [target]:
                        if isinstance(part, ast.Attribute) and getattr(part.value, "id", None) in trees:
                            rebound[part.value.id].add(part.attr)
    assert {"_signalled", "_held", "_held_since"} <= rebound["signals"]
    assert {"_report", "_quiet", "_warnings", "_line_prefix"} <= rebound["report"]
    assert "_IN_WORKER" in rebound["outputs"]
    # (Imports anywhere, a function's own too.)
    by_name = [f"{module} imports {node.module}.{alias.name}" for module, tree in trees.items()
               for node in ast.walk(tree)
               if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module in trees
               for alias in node.names if alias.name in rebound[node.module]]
    assert by_name == []


# --------------------------------------------------------------------------- error paths

def test_missing_input(tmp_path):
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "nope.obj", "--out", out, "--step", "curvature")
    assert_failed(proc, EXIT_FAILED, "nope.obj: no such file")
    assert no_files(out)


def test_unknown_step_and_unsupported_or_directory_input(tmp_path, inputs):
    out = tmp_path / "out"
    assert_failed(run_batch(inputs / "ball.obj", "--out", out, "--step", "smooth:lowpass"), EXIT_USAGE,
                  "method='lowpass'")
    assert_failed(run_batch(inputs / "mesh.xyz", "--out", out), EXIT_FAILED, "unsupported format '.xyz'")
    # a folder is expanded; ball.obj, ball.ply and ball.stl there would overwrite each other
    assert_failed(run_batch(inputs, "--out", out), EXIT_USAGE, "would both write 'ball.*'")
    assert_failed(run_batch(inputs / "*.none", "--out", out), EXIT_FAILED, "*.none: no mesh file matches")
    assert no_files(out)


@needs_bpy
@pytest.mark.parametrize("name, args, fragment", [
    ("garbage.ply", ["--step", "curvature"], "garbage.ply: cannot read: PLY Importer"),
    ("nothing.obj", ["--step", "curvature"], "nothing.obj: no mesh object"),
    ("camera_only.blend", ["--step", "curvature"], "camera_only.blend: no mesh object"),
    ("zero.stl", [], "zero.stl: the mesh is empty"),
    ("loose.obj", ["--step", "smooth"], "step 1 (smooth method=UNIFORM iterations=10 step=0.5) failed: "
                                        "'loose' has no faces"),
    ("scene.blend", ["--step", "enhance:vertex_group=Nope"], "'Ball' has no vertex group 'Nope'"),
    ("nan.blend", ["--step", "save:before", "--step", "curvature:gaussian"],
     "step 2 (curvature kind=GAUSSIAN area=BARYCENTRIC) failed: 'Icosphere' has 1 vertex with NaN"),
])
def test_processing_errors(tmp_path, inputs, name, args, fragment):
    out = tmp_path / "deep" / "out"
    proc = run_batch(inputs / name, "--out", out, "--values", "npy,csv", *args)
    assert_failed(proc, EXIT_FAILED, fragment)
    assert not (tmp_path / "deep").exists()  # folders it created are removed again


@needs_bpy
def test_a_failing_input_writes_nothing_for_the_others(tmp_path, inputs):
    out = tmp_path / "out"
    out.mkdir()
    proc = run_batch(inputs / "ball.obj", inputs / "loose.obj", "--out", out, "--format", "ply,obj,blend",
                     "--values", "npy,csv", "--step", "curvature", "--step", "save:first", "--step", "smooth")
    assert_failed(proc, EXIT_FAILED, "loose.obj: step 1 (curvature")
    assert "[2/3] save label=first" in proc.stdout  # ball.obj was processed and staged ...
    assert os.listdir(out) == []                     # ... but nothing is left: no output, no temp file


# --------------------------------------------------------------------------- end to end, per input format

def progress_lines(stdout):
    return [line for line in stdout.splitlines() if line.startswith("[")]


@needs_bpy
@pytest.mark.parametrize("fmt", ["obj", "ply", "stl"])
def test_end_to_end_file_formats(tmp_path, inputs, fmt):
    out = tmp_path / "result"
    proc = run_batch(inputs / f"ball.{fmt}", "--out", out, "--values", "npy,csv",
                     "--step", "smooth:uniform,iterations=2", "--step", "curvature:mean",
                     "--step", "curvature:gaussian,area=voronoi")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    lines = progress_lines(proc.stdout)
    assert len(lines) == 3 and lines[0].startswith("[1/3] smooth method=UNIFORM iterations=2 step=0.5: ")
    assert lines[2].startswith("[3/3] curvature kind=GAUSSIAN area=VORONOI: ") and " s (" in lines[2]
    assert proc.stdout.strip().splitlines()[-1] == f"Outputs in {out}"
    assert sorted(os.listdir(out)) == ["ball.csv", "ball.gaussian_curvature.npy", "ball.mean_curvature.npy",
                                       "ball.ply", "ball.positions.npy"]
    table = read_ply(out / "ball.ply")
    n = len(sphere()[0])
    assert len(table) == n  # STL is welded back to the shared vertices
    H, K = np.load(out / "ball.mean_curvature.npy"), np.load(out / "ball.gaussian_curvature.npy")
    np.testing.assert_array_equal(table["mean_curvature"], H)
    np.testing.assert_array_equal(table["gaussian_curvature"], K)
    positions = np.load(out / "ball.positions.npy")
    np.testing.assert_array_equal(np.column_stack([table["x"], table["y"], table["z"]]), positions)
    assert {"red", "green", "blue"} <= set(table.dtype.names)
    # A (slightly smoothed) sphere of radius ~2: H ~ 1/2, K ~ 1/4 (median: the poles are irregular).
    radius = np.linalg.norm(positions, axis=1).mean()
    assert 1.8 < radius < 2.0
    assert np.median(H) == pytest.approx(1 / radius, rel=0.05)
    assert np.median(K) == pytest.approx(1 / radius**2, rel=0.1)
    csv = np.genfromtxt(out / "ball.csv", delimiter=",", names=True)
    assert csv.dtype.names == ("vertex", "x", "y", "z", "mean_curvature", "gaussian_curvature")
    np.testing.assert_allclose(csv["mean_curvature"], H, rtol=1e-6)


@needs_bpy
def test_end_to_end_blend_all_meshes_and_every_output_format(tmp_path, inputs):
    out = tmp_path / "result"
    proc = run_batch(inputs / "scene.blend", "--out", out, "--format", "ply,obj,blend", "--values", "csv",
                     "--step", "smooth:vertex_group=Top", "--step", "curvature:uniform")
    assert proc.returncode == 0, proc.stderr
    assert "2 mesh objects" in proc.stdout
    assert sorted(os.listdir(out)) == ["scene.Ball.csv", "scene.Ball.ply", "scene.Box.csv", "scene.Box.ply",
                                       "scene.blend", "scene.obj"]
    box = read_ply(out / "scene.Box.ply")  # the hidden cube was processed too, in world coordinates
    box = box  # the hidden cube was processed too, in world coordinates
    assert len(box) == 8 and box["x"].mean() == pytest.approx(5.0)
    assert "mean_curvature_uniform" in box.dtype.names
    ball = read_ply(out / "scene.Ball.ply")
    assert len(ball) == 162
    radius = np.linalg.norm(np.column_stack([ball["x"], ball["y"], ball["z"]]), axis=1)
    np.testing.assert_allclose(radius[ball["z"] < 0], 2.0, rtol=1e-6)  # outside the group: unmoved
    assert radius[ball["z"] > 1].max() < 1.99                          # inside: smoothed inwards
    with open(out / "scene.obj") as f:
        text = f.read()
    assert text.count("\no ") + text.startswith("o ") == 2
    # The written .blend reads back through the script itself, with the attribute in it.
    again = run_batch(out / "scene.blend", "--out", tmp_path / "again", "--values", "npy")
    assert again.returncode == 0, again.stderr
    values = np.load(tmp_path / "again" / "scene.Box.mean_curvature_uniform.npy")
    csv = np.genfromtxt(out / "scene.Box.csv", delimiter=",", names=True)
    np.testing.assert_allclose(values, csv["mean_curvature_uniform"], rtol=1e-6)


@needs_bpy
def test_blend_objects_of_a_hidden_collection_are_processed_too(tmp_path, inputs):
    # The script selects every mesh of the file: shown or not, each is meant.
    out = tmp_path / "collections"
    proc = run_batch(inputs / "collections.blend", "--out", out, "--step", "smooth:uniform,iterations=5")
    assert proc.returncode == 0, proc.stderr
    for name, centre in (("Shown", 0.0), ("InHiddenCollection", 4.0)):
        ply = read_ply(out / f"collections.{name}.ply")
        radius = np.linalg.norm(np.column_stack([ply["x"] - centre, ply["y"], ply["z"]]), axis=1)
        assert radius.max() < 0.99, name  # smoothed inwards
    # A .blend output keeps the file's visibility: the collection hidden, its object smoothed.
    proc = run_batch(inputs / "collections.blend", "--out", out, "--format", "blend", "--step", "smooth")
    assert proc.returncode == 0, proc.stderr
    probe = subprocess.run([sys.executable, "-c", textwrap.dedent(f"""
        import bpy, numpy as np
        bpy.ops.wm.open_mainfile(filepath={str(out / 'collections.blend')!r})
        away = bpy.data.objects['InHiddenCollection']
        co = np.array([v.co[:] for v in away.data.vertices])
        print(bpy.context.view_layer.layer_collection.children['Hidden'].hide_viewport,
              away.visible_get(), float(np.linalg.norm(co, axis=1).max()) < 0.99)
    """)], capture_output=True, text=True, timeout=120)
    assert probe.stdout.split()[-3:] == ["True", "False", "True"], probe.stdout + probe.stderr


@needs_bpy
def test_blend_objects_are_measured_at_their_world_scale(tmp_path, inputs):
    # The outputs hold world positions: the values beside them describe that shape (a sphere of
    # world radius 3 has H = 1/3), whatever parent, rotation or shared mesh made it so.
    out = tmp_path / "scaled"
    proc = run_batch(inputs / "scaled.blend", "--out", out, "--values", "csv", "--step", "curvature:mean",
                     "--step", "smooth:iterations=2")
    assert proc.returncode == 0, proc.stderr
    out2 = tmp_path / "scaled_h"
    assert run_batch(inputs / "scaled.blend", "--out", out2, "--step", "curvature:mean").returncode == 0
    for name, radius, centre in (("Big", 3.0, (10.0, 0.0, 0.0)), ("Twin", 1.0, (0.0, 0.0, 0.0))):
        ply = read_ply(out2 / f"scaled.{name}.ply")
        xyz = np.column_stack([ply["x"], ply["y"], ply["z"]]).astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(xyz - centre, axis=1), radius, rtol=1e-5)
        np.testing.assert_allclose(np.median(ply["mean_curvature"]), 1.0 / radius, rtol=0.02)
        smoothed = np.genfromtxt(out / f"scaled.{name}.csv", delimiter=",", names=True)
        shrunk = np.linalg.norm(np.column_stack([smoothed["x"], smoothed["y"], smoothed["z"]]) - centre, axis=1)
        assert (shrunk < radius).all() and (shrunk > 0.95 * radius).all()


@needs_bpy
def test_figure7_pipeline_save_reload_and_out_file(tmp_path, inputs):
    """enhance, smooth 3x uniform, enhance — one command; snapshots with save; reload starts over."""
    out = tmp_path / "fig7.obj"
    proc = run_batch(inputs / "ball.ply", "--out", out, "--values", "npy",
                     "--step", "curvature:mean", "--step", "save:original",
                     "--step", "enhance", "--step", "smooth:uniform,iterations=3", "--step", "enhance:alpha=1.5",
                     "--step", "reload", "--step", "smooth:cotan,iterations=0")
    assert proc.returncode == 0, proc.stderr
    steps = [line.split(":")[0] for line in progress_lines(proc.stdout)]
    assert steps == ["[1/7] curvature kind=MEAN area=BARYCENTRIC", "[2/7] save label=original",
                     "[3/7] enhance method=COTAN iterations=10 alpha=2",
                     "[4/7] smooth method=UNIFORM iterations=3 step=0.5",
                     "[5/7] enhance method=COTAN iterations=10 alpha=1.5", "[6/7] reload",
                     "[7/7] smooth method=COTAN iterations=0 step=0.5"]
    assert "note: removed mean_curvature" in proc.stdout  # step 3 moved the mesh the values describe
    assert sorted(os.listdir(tmp_path)) == ["fig7.obj", "fig7.original.mean_curvature.npy", "fig7.original.obj",
                                            "fig7.original.positions.npy", "fig7.positions.npy"]
    V = sphere()[0]
    # After reload and 0 iterations the result is the input again; the snapshot too.
    np.testing.assert_allclose(np.load(tmp_path / "fig7.positions.npy"), V, atol=1e-6)
    np.testing.assert_allclose(np.load(tmp_path / "fig7.original.positions.npy"), V, atol=1e-6)
    assert np.load(tmp_path / "fig7.original.mean_curvature.npy").shape == (len(V),)


# --------------------------------------------------------------------------- many inputs, end to end

def listing(folder):
    return sorted(os.path.relpath(os.path.join(root, f), folder) for root, _, files in os.walk(folder) for f in files)


@needs_bpy
def test_jobs_folder_and_glob_with_a_bad_and_a_crashing_input(tmp_path, inputs):
    """--jobs 2 over a folder tree and a glob: a refused mesh and a worker that dies mid-write fail
    alone (reported in the table and on stderr, exit 1, none of their files left, not even temporary
    ones); every other input is written."""
    scans = tmp_path / "scans"
    (scans / "sub").mkdir(parents=True)
    V, F = sphere()
    write_obj(scans / "good1.obj", V, F)
    write_ply_ascii(scans / "sub" / "good2.ply", V, F)
    write_obj(scans / "crash.obj", V, F)
    (scans / "loose.obj").write_text((inputs / "loose.obj").read_text())
    other = tmp_path / "other"
    other.mkdir()
    write_stl(other / "good3.stl", V, F)
    out = tmp_path / "out"
    proc = run_batch(scans, other / "*.stl", "--recursive", "--jobs", "2", "--out", out, "--format", "ply,obj",
                     "--values", "npy,csv", "--step", "smooth:iterations=1", "--step", "principal",
                     env={"LAPIS_BATCH_TEST_CRASH": "crash."})
    assert proc.returncode == EXIT_FAILED, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stdout + proc.stderr
    errors = sorted(proc.stderr.strip().splitlines())
    assert len(errors) == 2 and all(line.startswith("lapis_batch: error: ") for line in errors), proc.stderr
    assert f"{scans}/crash.obj: the worker process was killed by SIGKILL while processing it" in errors[0]
    assert f"{scans}/loose.obj: step 1 (smooth method=UNIFORM iterations=1 step=0.5) failed: 'loose' has no " \
           "faces" in errors[1]
    per_input = ["{0}.ply", "{0}.obj", "{0}.positions.npy", "{0}.principal_curvature_max.npy",
                 "{0}.principal_curvature_min.npy", "{0}.shape_index.npy", "{0}.curvedness.npy", "{0}.csv"]
    expected = [p.format(stem) for stem in ("good1", "sub/good2", "good3") for p in per_input]
    assert listing(out) == sorted(expected)  # nothing of crash or loose, no temporary file
    table = proc.stdout[proc.stdout.index("lapis: summary of 5 inputs"):].splitlines()
    rows = {line.split()[0]: line for line in table[2:7]}
    assert sorted(rows) == sorted(f"{p}" for p in (scans / "crash.obj", scans / "good1.obj", scans / "loose.obj",
                                                   scans / "sub" / "good2.ply", other / "good3.stl"))
    n = len(V)
    for name in ("good1.obj", "sub/good2.ply"):
        words = rows[str(scans / name)].split()
        assert words[1:3] == ["ok", f"{n}"] and words[4] == "s"
        stem = name.rsplit(".", 1)[0]
        assert " ".join(words[5:]) == ", ".join(p.format(stem) for p in per_input)
    assert rows[str(scans / "loose.obj")].split()[1:3] == ["FAILED", "3"]
    assert rows[str(scans / "crash.obj")].split()[1:3] == ["FAILED", "-"]
    assert "lapis: 3 ok, 2 FAILED, 24 files written in " in proc.stdout and "(2 processes)" in proc.stdout
    assert proc.stdout.strip().splitlines()[-1] == f"Outputs in {out}"
    shape_index = np.load(out / "sub" / "good2.shape_index.npy")
    np.testing.assert_array_equal(read_ply(out / "sub" / "good2.ply")["shape_index"], shape_index)


@needs_bpy
def test_a_run_where_every_input_failed_points_to_no_output_folder(tmp_path, inputs):
    out = tmp_path / "out"
    proc = run_batch(inputs / "garbage.ply", "--out", out, "-k")
    assert proc.returncode == EXIT_FAILED
    assert "lapis: 0 ok, 1 FAILED, 0 files written in " in proc.stdout
    assert "Outputs in" not in proc.stdout and not out.exists()


@needs_bpy
def test_keep_going_in_one_process_and_usage_errors_before_any_work(tmp_path, inputs):
    out = tmp_path / "out"
    proc = run_batch(inputs / "nothing.obj", inputs / "ball.obj", inputs / "gone.obj", "--keep-going", "--out", out,
                     "--step", "curvature:gaussian")
    assert proc.returncode == EXIT_FAILED, proc.stderr
    assert proc.stderr.count("lapis_batch: error: ") == 2
    assert "nothing.obj: no mesh object" in proc.stderr and "gone.obj: no such file" in proc.stderr
    assert os.listdir(out) == ["ball.ply"]
    assert "lapis: 1 ok, 2 FAILED, 1 file written in " in proc.stdout and "(1 process)" in proc.stdout
    # A parameter neither the table nor the operator knows stops a parallel run before any work.
    out2 = tmp_path / "out2"
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--jobs", "2", "--out", out2,
                     "--step", "smooth:iters=3")
    assert_failed(proc, EXIT_USAGE, "unknown parameter 'iters' for step 'smooth' (parameters: method, iterations")
    assert no_files(out2)


def shape_index_of(H, K):
    root = np.sqrt(np.maximum(H * H - K, 0.0))
    k1, k2 = H + root, H - root
    return (2 / np.pi) * np.arctan2(k1 + k2, k1 - k2)


@needs_bpy
def test_principal_curvatures_shape_index_on_a_torus_and_a_sphere(tmp_path, inputs):
    out = tmp_path / "out"
    proc = run_batch(inputs / "torus.ply", inputs / "ball.ply", "--out", out, "--values", "npy,csv",
                     "--step", "principal:curvedness")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert "principal display=curvedness area=VORONOI" in proc.stdout
    assert "lapis: summary of 2 inputs" in proc.stdout  # several inputs: a table, all or nothing
    Vt = torus(48, 24, 2.0, 0.7)[0]
    S = np.load(out / "torus.shape_index.npy")
    assert S.shape == (len(Vt),) and S.min() >= -1 and S.max() <= 1
    H, K = torus_curvature(Vt, 2.0, 0.7)
    np.testing.assert_allclose(S, shape_index_of(H, K), atol=0.03)
    assert S.min() < 0.25 and S.max() > 0.6  # ridge-like inside (k2 < 0), cap-like outside
    k1, k2 = np.load(out / "torus.principal_curvature_max.npy"), np.load(out / "torus.principal_curvature_min.npy")
    assert (k1 >= k2).all()
    np.testing.assert_allclose(k1, 1 / 0.7, rtol=0.03)  # the tube's curvature
    np.testing.assert_allclose(np.load(out / "torus.curvedness.npy"), np.sqrt((k1**2 + k2**2) / 2), rtol=1e-5)
    table = read_ply(out / "torus.ply")
    for name in lapisbatch.common.PRINCIPAL_ATTRIBUTES:
        np.testing.assert_array_equal(table[name], np.load(out / f"torus.{name}.npy"))
    csv = np.genfromtxt(out / "ball.csv", delimiter=",", names=True)
    assert csv.dtype.names == ("vertex", "x", "y", "z", *lapisbatch.common.PRINCIPAL_ATTRIBUTES)
    sphere_index = np.load(out / "ball.shape_index.npy")
    assert np.median(sphere_index) > 0.95 and sphere_index.min() >= -1 and sphere_index.max() <= 1  # a cap


@needs_bpy
def test_use_evaluated_measures_the_mesh_with_its_modifiers(tmp_path, inputs):
    out = tmp_path / "out"
    proc = run_batch(inputs / "displaced.blend", "--out", out, "--values", "npy",
                     "--step", "curvature:mean,use_evaluated=1", "--step", "principal:k1,use_evaluated=1",
                     "--step", "save:evaluated", "--step", "curvature:mean")
    assert proc.returncode == 0, proc.stderr
    assert "curvature kind=MEAN area=BARYCENTRIC use_evaluated=1" in proc.stdout
    # Displace moves the radius-2 sphere out to radius 3; the base mesh is untouched.
    assert np.median(np.load(out / "displaced.evaluated.mean_curvature.npy")) == pytest.approx(1 / 3, rel=0.03)
    assert np.median(np.load(out / "displaced.evaluated.principal_curvature_max.npy")) == \
        pytest.approx(1 / 3, rel=0.05)
    assert np.median(np.load(out / "displaced.mean_curvature.npy")) == pytest.approx(1 / 2, rel=0.03)


@needs_bpy
def test_enhance_repair_equals_the_core_on_the_same_float32_positions(tmp_path, inputs):
    from addon.core.enhancement import enhance_and_repair
    from addon.core.topology import MeshTopology

    out = tmp_path / "out"
    proc = run_batch(inputs / "noisy.ply", "--out", out, "--values", "npy",
                     "--step", "repair:rounds=2,alpha=2.5,repair_iterations=2,max_extra_repair=5")
    assert proc.returncode == 0, proc.stderr
    assert "[1/1] enhance_repair rounds=2 method=COTAN iterations=10 alpha=2.5 repair_iterations=2 " \
           "max_extra_repair=5: " in proc.stdout
    V, F = sphere()
    written = read_ply(out / "noisy.ply")
    data = open(inputs / "noisy.ply").read().split("end_header\n")[1].split("\n")[:len(V)]
    V32 = np.array([[float(x) for x in line.split()] for line in data], dtype=np.float32)
    expected, log = enhance_and_repair(V32.astype(np.float64), MeshTopology.from_triangles(len(V), F), 2, "COTAN",
                                       10, 2.5, 0.5, 2, 5)
    assert log and np.abs(expected - V32).max() > 0.01  # it did move the mesh
    positions = np.load(out / "noisy.positions.npy")
    np.testing.assert_allclose(positions, expected, rtol=0, atol=2e-6)
    np.testing.assert_array_equal(np.column_stack([written["x"], written["y"], written["z"]]), positions)


@needs_bpy
def test_jobs_crash_leaves_no_folder_and_spares_the_others(tmp_path):
    """The folder a dead worker made is removed at the end if empty, never while others write."""
    scans = tmp_path / "scans"
    (scans / "deep" / "er").mkdir(parents=True)
    V, F = sphere()
    write_obj(scans / "deep" / "er" / "crash.obj", V, F)
    for k in range(3):
        write_obj(scans / f"good{k}.obj", V, F)
    out = tmp_path / "out"
    proc = run_batch(scans, "--recursive", "--jobs", "2", "--out", out, "--format", "obj",
                     "--step", "smooth:iterations=1", env={"LAPIS_BATCH_TEST_CRASH": "crash."})
    assert proc.returncode == EXIT_FAILED, (proc.stdout, proc.stderr)
    assert listing(out) == [f"good{k}.obj" for k in range(3)]
    assert not (out / "deep").exists()


@needs_bpy
def test_sigterm_writes_nothing_and_says_so(tmp_path, inputs):
    # A scheduler's SIGTERM (timeout, job canceled) ends the run like Ctrl-C: the staged files go.
    out = tmp_path / "out"
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--out", out, "--values", "csv",
                     "--step", "curvature", env={"LAPIS_BATCH_TEST_CRASH": "torus.", "LAPIS_BATCH_TEST_SIGNAL": "TERM"})
    assert proc.returncode == 128 + 15, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().splitlines() == ["lapis_batch: terminated (nothing of the unfinished work was written)"]
    assert listing(out) == []  # neither ball's finished outputs nor any temporary file


@needs_bpy
def test_sigterm_to_the_parent_stops_the_workers(tmp_path, inputs):
    out, scratch = tmp_path / "out", tmp_path / "scratch"
    scratch.mkdir()
    # Work no machine finishes before the signal: a fast CI did 100,000 iterations on the ball in under 3 s.
    endless = [arg for _ in range(50) for arg in ("--step", "smooth:iterations=100000")]
    proc = subprocess.Popen([sys.executable, SCRIPT, str(inputs / "ball.obj"), str(inputs / "noisy.ply"), "--jobs", "2",
                             "--out", str(out), *endless],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, TMPDIR=str(scratch)))
    deadline = time.monotonic() + 120
    while len(glob.glob(str(scratch / "lapis-batch-*" / "worker-*.err"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    job_dir = glob.glob(str(scratch / "lapis-batch-*"))[0]
    time.sleep(3)  # the workers are smoothing now
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + 15, err
    assert "terminated" in err
    workers = [pid for pid in os.listdir("/proc") if pid.isdigit() and _cmdline_has(pid, job_dir)]
    assert workers == []  # none left running on its own (it would have written its outputs later)
    assert not os.path.exists(job_dir)
    assert listing(out) == []



@needs_bpy
def test_an_input_a_stopped_worker_did_not_start_is_not_run(tmp_path, inputs):
    """A worker a signal stops once it has written its input's record was still sent the next
    input, which was then FAILED ("while processing it") though no one had tried it."""
    import json

    shutil.copy(inputs / "ball.obj", tmp_path / "ballb.obj")
    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = run_batch(inputs / "ball.obj", tmp_path / "ballb.obj", inputs / "torus.ply", "--jobs", "2", "--out", out,
                     "-q", "--report", report, env={"LAPIS_BATCH_TEST_CRASH": "ball", "LAPIS_BATCH_TEST_SIGNAL": "TERM",
                                                    "LAPIS_BATCH_TEST_AT": "committed"})
    assert proc.returncode == EXIT_FAILED, (proc.stdout, proc.stderr)
    assert listing(out) == ["ball.ply", "ballb.ply"]
    [error] = proc.stderr.strip().splitlines()
    assert error.startswith(f"lapis_batch: error: {inputs / 'torus.ply'}: the worker process exited with code 143 "
                            "before it started it: lapis_batch: terminated"), error
    row = next(line for line in proc.stdout.splitlines() if line.startswith(f"  {inputs / 'torus.ply'} "))
    assert row.split()[1:3] == ["not", "run"], row
    assert "lapis: 2 ok, 0 FAILED, 1 not run, 2 files written in " in proc.stdout
    data = json.loads(report.read_text())
    assert data["exit_code"] == EXIT_FAILED and data["errors"] == [error]
    assert [r["status"] for r in data["inputs"]] == ["ok", "ok", "not run"]


@needs_bpy
def test_a_signal_to_the_whole_jobs_run_fails_no_input(tmp_path, inputs):
    """SIGTERM to the run's process group (a scheduler, Ctrl-C in a terminal) reaches its workers
    too: the one that was smoothing the big sphere was reported FAILED, not interrupted."""
    import json

    V, F = sphere(n_u=200, n_v=100)
    write_obj(tmp_path / "big.obj", V, F)
    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = subprocess.run([sys.executable, SCRIPT, str(inputs / "ball.obj"), str(tmp_path / "big.obj"),
                           str(inputs / "torus.ply"), str(inputs / "noisy.ply"), "--jobs", "2", "--out", str(out),
                           "-q", "--report", str(report), "--step", "smooth:iterations=20000"],
                          capture_output=True, text=True, timeout=300, start_new_session=True,
                          env=dict(os.environ, LAPIS_BATCH_TEST_CRASH="ball.", LAPIS_BATCH_TEST_SIGNAL="TERM",
                                   LAPIS_BATCH_TEST_AT="committed", LAPIS_BATCH_TEST_GROUP="1"))
    assert proc.returncode == 128 + 15, (proc.stdout, proc.stderr)
    assert [line for line in proc.stderr.splitlines() if not line.startswith("lapis_batch: warning: ")] == [
        "lapis_batch: terminated (nothing of the unfinished work was written; 1 file of the finished work was)"]
    assert "FAILED" not in proc.stdout and listing(out) == ["ball.ply"]
    data = json.loads(report.read_text())
    assert [r["status"] for r in data["inputs"]] == ["ok", "interrupted", "not run", "not run"]

@needs_bpy
@pytest.mark.parametrize("mode", [["-k"], ["-j", "2"]], ids=["keep-going", "jobs"])
def test_a_stopped_independent_run_still_tells_the_earlier_errors(tmp_path, inputs, mode):
    """The errors of the inputs that failed before a signal stopped the run were only in --report:
    they are on stderr too, before the "terminated" line, as at the end of a run that is not stopped."""
    import json

    write_obj(tmp_path / "nan.obj", *broken_sphere())
    # (with --jobs a missing file: failed before any worker starts, so before the signal)
    first = tmp_path / ("nan.obj" if mode == ["-k"] else "missing.obj")
    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = subprocess.run([sys.executable, SCRIPT, str(first), str(inputs / "ball.obj"), str(inputs / "torus.ply"),
                           *mode, "--out", str(out), "-q", "--report", str(report)],
                          capture_output=True, text=True, timeout=300, start_new_session=True,
                          env=dict(os.environ, LAPIS_BATCH_TEST_CRASH="ball.", LAPIS_BATCH_TEST_SIGNAL="TERM",
                                   LAPIS_BATCH_TEST_AT="committed", LAPIS_BATCH_TEST_GROUP="1"))
    assert proc.returncode == 128 + 15, (proc.stdout, proc.stderr)
    error = f"lapis_batch: error: {first}: " + (NONFINITE if mode == ["-k"] else "no such file")
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("lapis_batch: warning: ")]
    assert lines[0] == error and len(lines) == 2, proc.stderr  # (with --jobs torus may be done too)
    assert lines[1].startswith("lapis_batch: terminated (nothing of the unfinished work was written; ")
    data = json.loads(report.read_text())
    assert data["errors"] == lines and [r["status"] for r in data["inputs"]][:2] == ["FAILED", "ok"]


#: A sitecustomize that sends this process a signal when it first imports a given module: a
#: signal that lands inside Blender's start (``import bpy``), where no hook of the script reaches.
SIGNAL_ON_IMPORT = textwrap.dedent("""
    import os, signal, sys
    module, name, where = os.environ["LAPIS_TEST_SIGNAL_ON_IMPORT"].split(":")
    if ("--lapis-worker" in sys.argv) == (where == "worker"):
        class Finder:
            def find_spec(self, fullname, path=None, target=None):
                if fullname == module:
                    sys.meta_path.remove(self)
                    os.kill(os.getpid(), getattr(signal, "SIG" + name))
                return None
        sys.meta_path.insert(0, Finder())
""")


def signal_on_import(tmp_path, module, name, where="run"):
    """The environment that runs :data:`SIGNAL_ON_IMPORT` in the script (or in its workers)."""
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(SIGNAL_ON_IMPORT)
    path = os.pathsep.join([str(site)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
    return {"PYTHONPATH": path, "LAPIS_TEST_SIGNAL_ON_IMPORT": f"{module}:{name}:{where}"}


@needs_bpy
@pytest.mark.parametrize("module, name", [("numpy", "TERM"), ("bl_operators.anim", "TERM"), ("numpy", "INT"),
                                          ("addon", "TERM")])
def test_a_signal_while_blender_starts_stops_the_run(tmp_path, inputs, module, name):
    """Blender's start swallowed a KeyboardInterrupt (the run went on and exited 0), or crashed on
    a half-imported numpy (SIGSEGV, tracebacks): the signal waits until it has started."""
    out = tmp_path / "out"
    proc = run_batch(inputs / "ball.obj", "--out", out, "--step", "curvature",
                     env=signal_on_import(tmp_path, module, name))
    expected = "lapis_batch: terminated (nothing of the unfinished work was written)" if name == "TERM" else \
        "lapis_batch: interrupted (nothing of the unfinished work was written)"
    assert proc.returncode == (128 + 15 if name == "TERM" else 130), (proc.stdout, proc.stderr)
    assert proc.stderr.strip().splitlines() == [expected]
    assert "Traceback" not in proc.stdout
    assert no_files(out)


@needs_bpy
def test_a_signal_while_a_worker_starts_stops_that_worker(tmp_path, inputs):
    out = tmp_path / "out"
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--jobs", "2", "--out", out, "--step", "curvature",
                     env=signal_on_import(tmp_path, "numpy", "TERM", "worker"))
    assert proc.returncode == EXIT_FAILED, (proc.stdout, proc.stderr)
    errors = proc.stderr.strip().splitlines()
    assert len(errors) == 2 and all("the worker process exited with code 143 before it started it: "
                                    "lapis_batch: terminated" in line for line in errors), proc.stderr
    assert "lapis: 0 ok, 0 FAILED, 2 not run, 0 files written in " in proc.stdout
    assert "Traceback" not in proc.stdout
    assert no_files(out)


@needs_bpy
@pytest.mark.parametrize("at", ["commit", "committed"], ids=["after the first rename", "after the last"])
@pytest.mark.parametrize("mode", [[], ["-k"], ["-j", "2"]], ids=["all-or-nothing", "keep-going", "jobs"])
def test_sigterm_while_outputs_are_renamed_waits_for_the_last(tmp_path, inputs, mode, at):
    """All or nothing holds through the renames: a SIGTERM after the first of them stops the run
    once they are all done (it left the first alone before, the report saying none was written),
    and one after the last waits until the run has kept the record of what was written."""
    import json

    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--out", out, "--values", "csv", "-q",
                     "--report", report, *mode, env={"LAPIS_BATCH_TEST_CRASH": "ball.", "LAPIS_BATCH_TEST_SIGNAL": "TERM",
                                                     "LAPIS_BATCH_TEST_AT": at})
    data = json.loads(report.read_text())
    if mode == ["-j", "2"]:  # (the worker stops after sending its record; the other one is done too)
        assert proc.returncode == 0, (proc.stdout, proc.stderr)
        assert listing(out) == ["ball.csv", "ball.ply", "torus.csv", "torus.ply"]
    elif mode == ["-k"]:  # (ball is done when the signal stops the run)
        assert proc.returncode == 128 + 15, (proc.stdout, proc.stderr)
        assert proc.stderr.strip().splitlines() == [
            "lapis_batch: terminated (nothing of the unfinished work was written; 2 files of the finished work were)"]
        assert listing(out) == ["ball.csv", "ball.ply"]
    else:  # (the whole run is renamed together)
        assert proc.returncode == 128 + 15, (proc.stdout, proc.stderr)
        assert proc.stderr.strip().splitlines() == [
            "lapis_batch: terminated (nothing of the unfinished work was written; 4 files of the finished work were)"]
        assert listing(out) == ["ball.csv", "ball.ply", "torus.csv", "torus.ply"]
    assert data["exit_code"] == proc.returncode
    assert data["written"] == sorted(str(out / name) for name in listing(out))
    assert {os.path.basename(r["input"]): r["status"] for r in data["inputs"]}["ball.obj"] == "ok"



#: Runs the script with a SIGTERM right after the first rename of a commit, whose other temporary
#: files another program removes meanwhile: the rest of the commit fails.
SIGNAL_THEN_FAILED_COMMIT = textwrap.dedent("""
    import glob, os, signal, sys
    sys.path.insert(0, os.path.dirname(sys.argv[1]))
    import lapis_batch
    from lapisbatch import outputs
    def hook(name, point="stage"):
        if point == "commit" and name == "ball.ply":
            os.kill(os.getpid(), signal.SIGTERM)
            for tmp in glob.glob(os.path.join(os.environ["OUT"], ".*lapis-tmp-*")):
                os.remove(tmp)
    outputs._test_crash_hook = hook
    sys.exit(lapis_batch.main(sys.argv[2:]))
""")


@needs_bpy
@pytest.mark.parametrize("mode", [[], ["-k"]], ids=["all-or-nothing", "keep-going"])
def test_a_signal_during_a_commit_that_fails_still_stops_the_run(tmp_path, inputs, mode):
    """The signal held through the renames was dropped when one of them failed: the run exited 1,
    as if it had not been stopped. It exits as stopped, and says why the commit failed too; the
    rename done before the failed one is taken back (it stayed, and the line counted it)."""
    import json

    out, report = tmp_path / "out", tmp_path / "run.json"
    args = [inputs / "ball.obj", inputs / "torus.ply", "--out", out, "--values", "csv", "-q", "--report", report,
            *mode]
    proc = subprocess.run([sys.executable, "-c", SIGNAL_THEN_FAILED_COMMIT, SCRIPT, *map(str, args)],
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, OUT=str(out)))
    assert proc.returncode == 128 + 15, (proc.stdout, proc.stderr)
    failure = f"cannot write {out / 'ball.csv'}: its temporary file .ball.lapis-tmp-"
    lines = proc.stderr.strip().splitlines()
    assert lines[-1] == "lapis_batch: terminated (nothing of the unfinished work was written)", proc.stderr
    assert listing(out) == []
    data = json.loads(report.read_text())
    assert data["exit_code"] == 128 + 15 and data["errors"] == lines
    # (the run's own error line; with -k the input's, told before the run stops, as any earlier failure)
    assert len(lines) == 2 and lines[0].startswith(f"lapis_batch: error: {failure}"), proc.stderr
    assert lines[0].endswith("; no output was changed (the 1 file renamed into place before it was taken back)")
    [ball] = [r for r in data["inputs"] if r["input"] == str(inputs / "ball.obj")]
    if mode:
        assert ball["status"] == "FAILED" and ball["error"].startswith(failure)

@needs_bpy
@pytest.mark.parametrize("mode", [[], ["-j", "2"]], ids=["one process", "jobs"])
def test_a_commit_killed_halfway_keeps_the_earlier_file_and_says_how_to_put_it_back(tmp_path, inputs, mode):
    """SIGKILL right after a commit's first rename: the new ball.ply is beside the earlier
    ball.csv, and the earlier ball.ply is kept aside, its only copy. No run removes it (the next
    run's sweep did, as a temporary file): the next run (with --jobs, the parent at once, in the
    input's error) says what it is and how to put it back, and that puts it back."""
    import re

    out = tmp_path / "out"
    out.mkdir()
    (out / "ball.ply").write_text("old ply")
    (out / "ball.csv").write_text("old csv")
    others = [inputs / "torus.ply"] if mode else []
    args = [inputs / "ball.obj", *others, "--out", out, "--values", "csv", "--step", "curvature", "-q", *mode]
    proc = run_batch(*args, env={"LAPIS_BATCH_TEST_CRASH": "ball.ply", "LAPIS_BATCH_TEST_AT": "commit"})
    [kept] = [name for name in os.listdir(out) if lapisbatch.common._KEPT.fullmatch(name)]
    assert (out / kept).read_text() == "old ply" and (out / "ball.csv").read_text() == "old csv"
    assert (out / "ball.ply").read_bytes().startswith(b"ply\n")
    told = (f"{out / kept} is the earlier {out / 'ball.ply'}, kept aside by a run (pid {kept.split('-')[3]}) that did "
            "not finish renaming its outputs into place")
    if mode:  # (the worker died: the parent says so in ball's error, and goes on)
        assert proc.returncode == EXIT_FAILED, proc.stderr
        [line] = proc.stderr.strip().splitlines()
        assert line.startswith(f"lapis_batch: error: {inputs / 'ball.obj'}: the worker process was killed by SIGKILL "
                               f"while processing it; {told}"), line
    else:
        assert proc.returncode == -signal.SIGKILL, proc.stderr
    proc = run_batch(*args)
    assert proc.returncode == 0, proc.stderr
    [line] = proc.stderr.strip().splitlines()
    assert line.startswith(f"lapis_batch: warning: {told}"), line
    assert (out / kept).read_text() == "old ply" and (out / "ball.csv").read_text() != "old csv"
    assert sorted(os.listdir(out)) == sorted([kept, "ball.ply", "ball.csv"] + [f"torus.{ext}" for ext in ("ply", "csv")
                                                                               if others])
    [restore] = re.findall(r"put it back with (mv -- \S+ \S+),", line)
    subprocess.run(restore, shell=True, check=True)
    assert (out / "ball.ply").read_text() == "old ply" and kept not in os.listdir(out)


@needs_bpy
def test_a_killed_jobs_runs_folder_is_removed_by_the_next(tmp_path, inputs):
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    gone = subprocess.Popen(["true"])
    gone.wait()  # (a pid no process has now)
    tag = lapisbatch.common.PROCESS_TAG
    dead, alive = scratch / f"lapis-batch-{tag}-{gone.pid}-k1ll3d", scratch / f"lapis-batch-{tag}-{os.getpid()}-x"
    others = [alive, scratch / f"lapis-batch-0badc0de-{gone.pid}-x", scratch / "lapis-batch-old5x2"]
    for folder in [dead, *others]:
        (folder / "claims").mkdir(parents=True)
        (folder / "plan.json").write_text("{}")
    # Its worker still at work on an input: the folder is left to it.
    user = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)",
                             str(scratch / f"lapis-batch-{tag}-{gone.pid}-busy")])
    (scratch / f"lapis-batch-{tag}-{gone.pid}-busy").mkdir()
    others.append(scratch / f"lapis-batch-{tag}-{gone.pid}-busy")
    try:
        proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--jobs", "2", "--out", tmp_path / "out", "-q",
                         env={"TMPDIR": str(scratch)})
    finally:
        user.kill()
        user.wait()
    assert proc.returncode == 0, proc.stderr
    assert sorted(os.listdir(scratch)) == sorted(folder.name for folder in others)


def _cmdline_has(pid, text):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as handle:
            return text.encode() in handle.read()
    except OSError:
        return False


def test_an_exception_inside_an_operator_is_reported_by_its_last_line():
    traceback = ("Error: Python: Traceback (most recent call last):\n"
                 '  File "/x/operators/smooth.py", line 3, in execute\n    raise ValueError("boom")\n'
                 "ValueError: boom\nLocation: /x/scripts/lapis_batch.py:904\n")
    assert lapisbatch.blender_output._blender_message(RuntimeError(traceback)) == "ValueError: boom"
    assert lapisbatch.blender_output._blender_message(RuntimeError("Error: 'Ball' has no faces\n")) == "'Ball' has no faces"
    # Ctrl-C while an operator's Python code ran: Blender hands it on as a RuntimeError.
    interrupted = traceback.replace('raise ValueError("boom")\nValueError: boom', "time.sleep(1)\nKeyboardInterrupt")
    assert "KeyboardInterrupt\nLocation" in interrupted
    with pytest.raises(KeyboardInterrupt):
        lapisbatch.blender_output._blender_message(RuntimeError(interrupted))


@needs_bpy
def test_object_names_alike_as_file_names_get_numbered(tmp_path, inputs):
    out = tmp_path / "out"
    proc = run_batch(inputs / "names.blend", "--out", out, "--values", "csv", "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    assert listing(out) == sorted(f"names.{part}.{ext}" for part in ("Ball_A", "Ball_A-2", "ball_a-3")
                                  for ext in ("ply", "csv"))
    centres = sorted(float(np.genfromtxt(out / f"names.{part}.csv", delimiter=",", names=True)["x"].mean())
                     for part in ("Ball_A", "Ball_A-2", "ball_a-3"))
    np.testing.assert_allclose(centres, [0.0, 3.0, 6.0], atol=1e-6)  # three different objects


@needs_bpy
def test_a_folder_in_the_way_fails_before_anything_is_renamed(tmp_path, inputs):
    out = tmp_path / "out"
    (out / "torus.ply").mkdir(parents=True)
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--out", out, "--step", "curvature")
    assert_failed(proc, EXIT_FAILED, f"cannot write {out / 'torus.ply'}: a folder of that name is in the way")
    assert listing(out) == []  # ball.ply was not renamed into place either


@needs_bpy
def test_quiet_prints_nothing_and_a_lapis_ply_read_back_drops_its_stale_colours(tmp_path, inputs):
    first = run_batch(inputs / "ball.obj", "--out", tmp_path / "a", "-q", "--step", "curvature:uniform",
                      "--step", "curvature:mean")
    # Only where the outputs went: no progress, no importer timings, no operator reports.
    assert first.returncode == 0 and first.stderr == "", first.stderr
    # (Blender's own start-up log, which environment variables may turn on, is not its to silence.)
    assert first.stdout.splitlines()[-1:] == [f"Outputs in {tmp_path / 'a'}"], first.stdout
    for noise in ("import of", "export of", "Info:", "lapis-tmp", "step 1"):
        assert noise not in first.stdout, first.stdout
    # The colors not shown (the first curvature's) go as float channels, read back as values.
    assert "mean_curvature_uniform_color_r" in read_ply(tmp_path / "a" / "ball.ply").dtype.names
    again = run_batch(tmp_path / "a" / "ball.ply", "--out", tmp_path / "b", "-q", "--step", "smooth")
    assert again.returncode == 0, again.stderr
    names = read_ply(tmp_path / "b" / "ball.ply").dtype.names
    assert not any(name.startswith("mean_curvature") for name in names), names


# --------------------------------------------------------------------------- reruns, overwrites, pipes, NaN in files

@needs_bpy
def test_a_second_run_does_not_read_the_first_runs_outputs(tmp_path, inputs):
    """cd d; lapis_batch.py . -r, twice: the second run reads a.obj, not ./out/a.ply as well."""
    (tmp_path / "a.obj").write_text((inputs / "ball.obj").read_text())
    for run in (1, 2):
        proc = run_batch(".", "-r", "--step", "curvature", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    assert listing(tmp_path / "out") == ["a.ply"]  # no out/out/a.ply
    assert "lapis: left out 1 mesh file in the output folder out (an earlier run's outputs; " in proc.stdout


@needs_bpy
def test_an_input_is_not_overwritten_by_its_result(tmp_path, inputs):
    folder = tmp_path / "inplace"
    folder.mkdir()
    original = (inputs / "ball.ply").read_bytes()
    (folder / "a.ply").write_bytes(original)
    proc = run_batch(folder, "--out", folder, "--step", "smooth")
    assert_failed(proc, EXIT_USAGE, f"--out {folder} would overwrite the input {folder / 'a.ply'}: "
                                    "give another --out folder")
    assert os.listdir(folder) == ["a.ply"] and (folder / "a.ply").read_bytes() == original


@needs_bpy
@pytest.mark.skipif(not shutil.which("taskset"), reason="no taskset")
def test_jobs_0_on_one_cpu_keeps_going(tmp_path, inputs):
    """One CPU, as a machine (PYTHON_CPU_COUNT, Python 3.13) or a CPU set (taskset) has it."""
    out = tmp_path / "out"
    proc = subprocess.run(["taskset", "-c", "0", sys.executable, SCRIPT, str(inputs / "nothing.obj"),
                           str(inputs / "ball.obj"), "--jobs", "0", "--out", str(out), "--step", "curvature"],
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHON_CPU_COUNT="1"))
    assert proc.returncode == EXIT_FAILED, proc.stderr
    assert os.listdir(out) == ["ball.ply"]  # not all or nothing
    assert "lapis: 1 ok, 1 FAILED, 1 file written in " in proc.stdout and "(1 process)" in proc.stdout


def run_batch_without_reader(*args):
    """run_batch with a stdout pipe nobody reads (closed before the run starts): every write fails."""
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run([sys.executable, SCRIPT, *map(str, args)], stdout=write, stderr=subprocess.PIPE,
                              text=True, timeout=300)
    finally:
        os.close(write)
    proc.stdout = ""
    return proc


@needs_bpy
@pytest.mark.parametrize("options", [[], ["--jobs", "2"]], ids=["one process", "jobs"])
def test_a_closed_stdout_stops_the_printing_not_the_run(tmp_path, inputs, options):
    """lapis_batch.py a.obj b.obj ... | head -1: once the reader is gone, the progress and summary
    go nowhere (Python raised BrokenPipeError, Blender 5's importers aborted the process); the files
    are written, errors still reach stderr, the exit code is the run's."""
    out = tmp_path / "out"
    proc = run_batch_without_reader(inputs / "ball.obj", inputs / "torus.ply", "--out", out, "--values", "csv",
                                    "--format", "ply,obj", *options, "--step", "smooth:iterations=1",
                                    "--step", "curvature")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert listing(out) == ["ball.csv", "ball.obj", "ball.ply", "torus.csv", "torus.obj", "torus.ply"]
    proc = run_batch_without_reader(inputs / "ball.obj", inputs / "loose.obj", "--out", tmp_path / "out2", *options,
                                    "--step", "smooth")
    assert_failed(proc, EXIT_FAILED, "'loose' has no faces")


@needs_bpy
@pytest.mark.parametrize("options", [["-k"], ["--jobs", "2"]], ids=["one process", "jobs"])
def test_errors_and_progress_into_one_pipe_keep_their_lines_and_order(tmp_path, inputs, options):
    # 2>&1 | tee log: stderr goes through the same relay as stdout, so no error line lands in the
    # middle of a progress line (it did, now and then, when it went out beside the relay).
    proc = subprocess.run([sys.executable, SCRIPT, str(inputs / "loose.obj"), str(inputs / "ball.obj"),
                           str(inputs / "nothing.obj"), "--out", str(tmp_path / "out"), *options, "--step", "smooth"],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=300)
    assert proc.returncode == EXIT_FAILED
    lines = proc.stdout.splitlines()
    errors = [i for i, line in enumerate(lines) if "lapis_batch: error:" in line]
    assert len(errors) == 2 and all(lines[i].startswith("lapis_batch: error: ") for i in errors), proc.stdout
    assert errors[0] > next(i for i, line in enumerate(lines) if line.startswith("Outputs in "))  # after it


@needs_bpy
def test_keep_going_names_the_files_an_earlier_run_left_for_a_failed_input(tmp_path, inputs):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    out.mkdir()
    for name in ("a.obj", "b.x.obj"):
        (src / name).write_text((inputs / "ball.obj").read_text())
    (src / "b.obj").write_text("# no geometry: fails this time\n")
    earlier = ["b.ply", "b.csv", "b.before.ply", "b.x.ply", "b.x.csv", "a.ply", "b.notes.txt", "bb.ply"]
    for name in earlier:
        (out / name).write_text("an earlier run's")
    proc = run_batch(src / "a.obj", src / "b.obj", src / "b.x.obj", "-k", "--out", out, "--values", "csv",
                     "--step", "curvature")
    assert proc.returncode == EXIT_FAILED, proc.stderr
    # b.x.* are input b.x's (written again now), b.notes.txt and bb.ply no output of b's.
    note = f"(an earlier run's b.before.ply, b.csv, b.ply are still in {out}{os.sep})"
    assert_failed(proc, EXIT_FAILED, f"{src / 'b.obj'}: no mesh object {note}")
    row = next(line for line in proc.stdout.splitlines() if line.startswith(f"  {src / 'b.obj'} "))
    assert "FAILED" in row and row.endswith(note)
    assert all((out / name).exists() for name in earlier)  # listed, not removed
    assert (out / "b.ply").read_text() == "an earlier run's"


@needs_bpy
def test_a_failed_input_in_the_output_folder_is_not_called_an_earlier_output(tmp_path, inputs):
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "part.obj").write_text("# no geometry\n")
    (scans / "part.ply").write_text("an earlier run's")
    proc = run_batch(scans / "part.obj", "--out", scans, "-k", "--step", "smooth")
    assert proc.returncode == EXIT_FAILED
    assert f"(an earlier run's part.ply is still in {scans}{os.sep})" in proc.stderr  # not part.obj


@needs_bpy
def test_a_killed_run_leaves_temporaries_the_next_run_removes(tmp_path, inputs):
    out = tmp_path / "out"
    proc = run_batch(inputs / "ball.obj", "--out", out, "--values", "csv", "--step", "curvature",
                     env={"LAPIS_BATCH_TEST_CRASH": "ball.csv"})
    assert proc.returncode == -signal.SIGKILL
    [ply, csv] = sorted(os.listdir(out), key=lambda name: name.endswith(".csv"))
    tag = lapisbatch.common.PROCESS_TAG
    assert ply.startswith(f".ball.lapis-tmp-{tag}-") and ply.endswith("-0.ply") and csv.endswith("-1.csv")
    dead = ply.split("-")[3]
    (out / "sub").mkdir()
    others = [f".ball.lapis-tmp-{tag}-{os.getpid()}-0.ply",  # a run that is still writing (this process)
              f".ball.lapis-tmp-0badc0de-{dead}-0.ply",  # another host's or container's: its pid means nothing here
              f".ball.lapis-tmp-{dead}-0.ply",  # no tag
              f"ball.lapis-tmp-{tag}-{dead}-0.ply", f".ball.lapis-tmp-{tag}-{dead}-x.ply",
              f".ball.lapis-tmp-{tag}-{dead}.ply", f".ball.lapis-tmp-{tag}-{dead}-0.ply.keep",
              "sub/" + ply]  # other names, another folder
    for name in others:
        (out / name).write_text("x")
    proc = run_batch(inputs / "ball.obj", "--out", out, "--values", "csv", "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    assert listing(out) == sorted(["ball.csv", "ball.ply"] + others)



#: Runs the script killed (SIGKILL, as the OOM killer would) while it writes its --report.
KILLED_IN_REPORT = textwrap.dedent("""
    import json, os, signal, sys
    sys.path.insert(0, os.path.dirname(sys.argv[1]))
    import lapis_batch
    json.dump = lambda *args, **kwargs: os.kill(os.getpid(), signal.SIGKILL)
    sys.exit(lapis_batch.main(sys.argv[2:]))
""")


def test_a_run_killed_while_it_writes_its_report_leaves_a_temporary_the_next_run_removes(tmp_path):
    # The report's temporary file had no process tag: no sweep matched it, so it stayed for good.
    logs, report = tmp_path / "logs", tmp_path / "logs" / "run.json"
    args = [tmp_path / "nope.obj", "--report", report, "-q"]
    proc = subprocess.run([sys.executable, "-c", KILLED_IN_REPORT, SCRIPT, *map(str, args)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    [left] = os.listdir(logs)
    assert "lapis-tmp" in left
    proc = run_batch(*args)
    assert_failed(proc, EXIT_FAILED, "nope.obj: no such file")
    assert os.listdir(logs) == ["run.json"]

@needs_bpy
def test_an_output_name_near_the_longest_a_folder_takes_is_written(tmp_path, inputs):
    """The hidden temporary name is 30 bytes longer than the output's: its stem is cut short."""
    stem = "扫描" * 37 + "x"  # (223 bytes of UTF-8)
    shutil.copy(inputs / "ball.obj", tmp_path / f"{stem}.obj")
    out = tmp_path / "out"
    proc = run_batch(tmp_path / f"{stem}.obj", "--out", out, "--values", "npy", "-q", "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    assert listing(out) == sorted(f"{stem}.{name}" for name in ("ply", "positions.npy", "mean_curvature.npy"))
    name = lapisbatch.common._temporary_name(str(out), f"{stem}.mean_curvature.npy", 12)
    assert len(os.fsencode(name)) <= 255 and lapisbatch.common._TEMPORARY.fullmatch(name)
    assert name.endswith("-12.npy") and name.startswith(".扫描")


def test_a_commit_without_hold_leaves_no_signal_blocked(tmp_path):
    # A commit left SIGTERM and SIGINT blocked in the process that made it (here pytest), and
    # every process it started after (the mask is inherited): their signals waited for a commit.
    outputs = lapisbatch.outputs.Outputs()
    outputs.stage([(str(tmp_path / "a.ply"), lambda tmp: open(tmp, "w").close())], "a.obj")
    outputs.commit(lambda line: None)
    assert not signal.pthread_sigmask(signal.SIG_BLOCK, []) & {signal.SIGTERM, signal.SIGINT}
    assert lapisbatch.signals._held is None and lapisbatch.signals._held_since is None


def test_a_temporary_removed_by_another_program_is_a_clean_error(tmp_path):
    outputs = lapisbatch.outputs.Outputs()
    outputs.stage([(str(tmp_path / "a.ply"), lambda tmp: open(tmp, "w").close())], "a.obj")
    [(_, tmp)] = outputs.staged
    os.remove(tmp)  # (a program that took it for a leftover)
    with pytest.raises(lapisbatch.common.BatchError, match=r"cannot write .*a\.ply: its temporary file .* was removed"):
        outputs.commit(lambda line: None)
    outputs.discard()
    assert not (tmp_path / "a.ply").exists()


def staged_outputs(folder, names, text="new"):
    """Outputs of ``names`` in ``folder``, staged (each file holds ``text``)."""
    outputs = lapisbatch.outputs.Outputs()
    outputs.stage([(str(folder / name), lambda tmp: open(tmp, "w").write(text)) for name in names], "in.obj")
    return outputs


def test_a_rename_that_fails_takes_back_the_commits_renames(tmp_path):
    """All or nothing: the outputs renamed into place before the one that failed stayed there,
    the files they had replaced lost; now they are taken back and those files put back."""
    (tmp_path / "a.ply").write_text("old a")
    outputs = staged_outputs(tmp_path, ["a.ply", "b.ply", "c.ply"])
    tmp = outputs.staged[2][1]
    os.remove(tmp)  # (a program that took it for a leftover)
    written = len(lapisbatch.outputs._files_written)
    with pytest.raises(lapisbatch.common.BatchError) as failure:
        outputs.commit(lambda line: None)
    outputs.discard()
    assert str(failure.value) == (
        f"cannot write {tmp_path / 'c.ply'}: its temporary file {os.path.basename(tmp)} was removed meanwhile (by "
        "another program); no output was changed (the 2 files renamed into place before it were taken back)")
    assert sorted(os.listdir(tmp_path)) == ["a.ply"] and (tmp_path / "a.ply").read_text() == "old a"
    assert len(lapisbatch.outputs._files_written) == written  # (the "terminated" line counts none of them)


def commit_failing(monkeypatch, outputs, **wrappers):
    """Commit ``outputs`` on a file system that fails as ``wrappers`` say: each (name=function)
    is called as ``function(real, *args)`` in place of ``os.<name>``, ``real`` the os function.
    Returns the commit's BatchError, once os is whole again and the outputs are discarded."""
    with monkeypatch.context() as patch:
        for name, wrapper in wrappers.items():
            patch.setattr(os, name, functools.partial(wrapper, getattr(os, name)))
        with pytest.raises(BatchError) as failure:
            outputs.commit(lambda line: None)
    outputs.discard()
    return failure.value


@pytest.mark.parametrize("fails", ["folder made read-only", "folder put in its place"])
def test_a_rename_that_fails_changes_no_output(tmp_path, monkeypatch, fails):
    """The rename of two/b.ply fails as in a folder made read-only once one/a.ply is in place (as
    root, the test cannot make one: every link and rename into it fails), or as when a folder of
    its name was made after the commit's check."""
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "a.ply").write_text("old a")
    outputs = staged_outputs(tmp_path, ["one/a.ply", "two/b.ply", "two/c.ply"])
    (tmp_path / "two" / "b.ply").write_text("old b")
    a, b, two = str(tmp_path / "one" / "a.ply"), str(tmp_path / "two" / "b.ply"), str(tmp_path / "two")

    def read_only(dst):
        if fails == "folder made read-only" and os.path.dirname(dst) == two and os.path.exists(a) \
                and open(a).read() == "new":
            raise PermissionError(errno.EACCES, "Permission denied")

    def link(real, src, dst, **kwargs):
        read_only(dst)
        return real(src, dst, **kwargs)

    def replace(real, src, dst):
        read_only(dst)
        if fails == "folder put in its place" and dst == b and os.path.basename(src).startswith(".b.lapis-tmp-"):
            os.remove(b)  # (another program: the new b is about to be renamed in)
            os.mkdir(b)
        return real(src, dst)

    failure = commit_failing(monkeypatch, outputs, link=link, replace=replace)
    why = "Permission denied" if fails == "folder made read-only" else "Is a directory"
    assert str(failure) == (f"cannot write {b}: {why}; no output was changed (the 1 file renamed into place "
                            "before it was taken back)")
    assert os.listdir(tmp_path / "one") == ["a.ply"] and open(a).read() == "old a"
    assert os.listdir(two) == ["b.ply"]
    if fails == "folder made read-only":
        assert open(b).read() == "old b"
    else:  # (the folder stays: not ours)
        assert os.path.isdir(b)


def test_a_commit_keeps_no_replaced_file_and_moves_no_folder(tmp_path, monkeypatch):
    """A commit that succeeds leaves no file it replaced beside its outputs; on a file system
    without hard links they are moved aside instead, and a folder is never moved."""
    (tmp_path / "a.ply").write_text("old a")
    staged_outputs(tmp_path, ["a.ply", "b.ply"]).commit(lambda line: None)
    assert sorted(os.listdir(tmp_path)) == ["a.ply", "b.ply"] and (tmp_path / "a.ply").read_text() == "new"

    def no_link(src, dst, **kwargs):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_link)
    outputs = staged_outputs(tmp_path, ["a.ply", "b.ply"], "newer")
    os.remove(outputs.staged[1][1])
    with pytest.raises(lapisbatch.common.BatchError, match="no output was changed"):
        outputs.commit(lambda line: None)
    outputs.discard()
    assert sorted(os.listdir(tmp_path)) == ["a.ply", "b.ply"]
    assert [(tmp_path / name).read_text() for name in ("a.ply", "b.ply")] == ["new", "new"]
    staged_outputs(tmp_path, ["a.ply"], "newest").commit(lambda line: None)
    assert sorted(os.listdir(tmp_path)) == ["a.ply", "b.ply"] and (tmp_path / "a.ply").read_text() == "newest"
    (tmp_path / "d").mkdir()
    with pytest.raises(IsADirectoryError):
        lapisbatch.outputs._keep_aside(str(tmp_path / "d"), 0)
    assert sorted(os.listdir(tmp_path)) == ["a.ply", "b.ply", "d"]


def test_a_commit_that_cannot_be_taken_back_says_what_is_left(tmp_path, monkeypatch, capsys):
    """A rename that fails, and then the undo of one before it: a.ply's earlier file stays kept
    aside, the only copy of it. The error names it and says how to put it back, and no clean-up
    removes it, neither this run's nor a later run's (it had a temporary file's name, which the
    next run's sweep removed once this process was gone) nor a --jobs parent's after its worker."""
    (tmp_path / "a.ply").write_text("old a")
    outputs = staged_outputs(tmp_path, ["a.ply", "b.ply", "c.ply"])
    os.remove(outputs.staged[2][1])
    a, b, undoing = str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), []

    def replace(real, src, dst):  # (from the failed rename on, neither a nor b can be changed)
        if undoing and dst == a:
            raise PermissionError(errno.EACCES, "Permission denied")
        try:
            return real(src, dst)
        except FileNotFoundError:
            undoing.append(True)
            raise

    def remove(real, path):
        if undoing and path == b:
            raise PermissionError(errno.EACCES, "Permission denied")
        return real(path)

    failure = commit_failing(monkeypatch, outputs, replace=replace, remove=remove)
    [aside] = [name for name in os.listdir(tmp_path) if name.startswith(".a.")]
    kept = str(tmp_path / aside)
    assert lapisbatch.common._KEPT.fullmatch(aside) and not lapisbatch.common._TEMPORARY.fullmatch(aside)
    restore = f"mv -- {kept} {a}"
    assert str(failure).endswith(
        f"(by another program); and 2 files could not be taken back ({a}'s earlier file is kept as {kept}, which "
        f"no run removes: put it back with {restore}; {b} is this run's: remove it by hand)")
    assert (tmp_path / aside).read_text() == "old a" and (tmp_path / "a.ply").read_text() == "new"

    # The clean-ups, once this process is gone: a later run's sweep of the folder, and a --jobs
    # parent's after a worker that died (it removes the worker's temporary files by its pid).
    monkeypatch.setattr(lapisbatch.outputs, "_process_runs", lambda pid: False)
    monkeypatch.setattr(lapisbatch.outputs, "_swept", set())
    monkeypatch.setattr(lapisbatch.report, "_report", None)
    monkeypatch.setattr(lapisbatch.report, "_warnings", None)
    capsys.readouterr()
    lapisbatch.outputs.remove_dead_temporaries(str(tmp_path))
    warning = capsys.readouterr().err
    assert warning.startswith(f"lapis_batch: warning: {kept} is the earlier {a}, kept aside by a run (pid "
                              f"{os.getpid()}) that did not finish renaming its outputs into place"), warning
    assert f"({a} holds a newer file, and that run's other outputs may be new or earlier ones); no run removes " \
           f"it: put it back with {restore}, or, to keep the newer one, remove it\n" in warning
    pool = lapisbatch.jobs.WorkerPool(parse_args([str(tmp_path / "a.obj"), "--out", str(tmp_path)]), 2, None)
    pool.job_dir = str(tmp_path / "job")
    assert pool._clean_after_crash(os.getpid(), Input(str(tmp_path / "a.obj"))) == [warning.strip()[22:]]
    assert sorted(os.listdir(tmp_path)) == [aside, "a.ply", "b.ply"] and (tmp_path / aside).read_text() == "old a"
    # What the message says to do puts the earlier file back.
    subprocess.run(restore, shell=True, check=True)
    assert sorted(os.listdir(tmp_path)) == ["a.ply", "b.ply"] and (tmp_path / "a.ply").read_text() == "old a"


def gone_pid():
    """A pid no process has now."""
    gone = subprocess.Popen(["true"])
    gone.wait()
    return gone.pid


def test_a_file_kept_aside_by_a_killed_commit_is_told_and_kept_unless_it_is_the_output(tmp_path, monkeypatch):
    """What a killed commit left kept aside: a hard link of an output whose rename never came is
    removed (nothing is lost); one an output's name was cut short for is named after its output."""
    tag, dead = lapisbatch.common.PROCESS_TAG, gone_pid()
    (tmp_path / "a.ply").write_text("old a")
    os.link(tmp_path / "a.ply", tmp_path / f".a.lapis-kept-{tag}-{dead}-3.ply")
    (tmp_path / "b.ply").write_text("new b")
    (tmp_path / f".b.lapis-kept-{tag}-{dead}-4.ply").write_text("old b")  # (b.ply renamed in: the only copy)
    (tmp_path / f".c.lapis-kept-{tag}-{dead}-5.ply").write_text("old c")  # (moved aside: no hard links)
    long = "x" * 220 + ".mean_curvature.npy"
    (tmp_path / long).write_text("new")
    with monkeypatch.context() as patch:  # (named by the killed run)
        patch.setattr(os, "getpid", lambda: dead)
        cut = lapisbatch.common._temporary_name(str(tmp_path), long, 6, "kept")
    assert not cut.startswith("." + long[:-4])
    (tmp_path / cut).write_text("old")
    others = [f".d.lapis-kept-{tag}-{os.getpid()}-1.ply",  # a run that is still at its commit
              f".d.lapis-kept-0badc0de-{dead}-1.ply"]  # another host's or container's
    for name in others:
        (tmp_path / name).write_text("x")
    messages = lapisbatch.outputs.kept_aside_left(str(tmp_path))
    assert [message.split(", kept aside by a run ")[0] for message in messages] == [
        f"{tmp_path / f'.b.lapis-kept-{tag}-{dead}-4.ply'} is the earlier {tmp_path / 'b.ply'}",
        f"{tmp_path / f'.c.lapis-kept-{tag}-{dead}-5.ply'} is the earlier {tmp_path / 'c.ply'}",
        f"{tmp_path / cut} is the earlier {tmp_path / long}"], messages
    assert f"({tmp_path / 'c.ply'} is missing); no run removes it: put it back with mv -- " in messages[1]
    left = [f".b.lapis-kept-{tag}-{dead}-4.ply", f".c.lapis-kept-{tag}-{dead}-5.ply", cut, "a.ply", "b.ply", long]
    assert sorted(os.listdir(tmp_path)) == sorted(left + others)
    assert lapisbatch.outputs.kept_aside_left(str(tmp_path), os.getpid())[0].startswith(str(tmp_path / others[0]))
    # A commit of this process keeps d.ply's earlier file under its own name: one that a run left
    # whose pid this process has now (reused since) had it replaced, and then removed.
    monkeypatch.setattr(lapisbatch.report, "_report", None)
    monkeypatch.setattr(lapisbatch.report, "_warnings", None)
    (tmp_path / "d.ply").write_text("old d")
    staged_outputs(tmp_path, ["d.ply"]).commit(lambda line: None)  # (kept as number 1, as others[0])
    assert (tmp_path / "d.ply").read_text() == "new" and (tmp_path / others[0]).read_text() == "x"


#: Runs the script with Blender's exporter of SHORT_FORMAT made to write SHORT_BY bytes short
#: (all of them: -1), as it does on a full disk without a word.
SHORT_WRITE = textwrap.dedent("""
    import os, sys
    sys.path.insert(0, os.path.dirname(sys.argv[1]))
    import lapis_batch
    from lapisbatch.session import Session
    export = Session._export
    def short(self, fmt, tmp, objects, evaluated=False):
        export(self, fmt, tmp, objects, evaluated)
        if fmt == os.environ["SHORT_FORMAT"]:
            by = int(os.environ["SHORT_BY"])
            os.truncate(tmp, -by - 1 if by < 0 else os.path.getsize(tmp) - by)  # (by < 0: keep -by - 1 bytes)
    Session._export = short
    sys.exit(lapis_batch.main(sys.argv[2:]))
""")


def test_counting_lines_in_pieces_counts_each_once():
    # A one-byte pattern carried the whole 16 MB piece over to the next: 10M lines counted 26.8M.
    import io

    data = b"a b\n" * (10 << 20)  # 40 MB: three pieces
    assert lapisbatch.outputs._count_in(io.BytesIO(data), [b"\n"], b"") == [10 << 20]
    assert lapisbatch.outputs._count_in(io.BytesIO(data), [b"\na ", b"\n"]) == [10 << 20, 10 << 20]


def pyramid_with_a_loose_edge(path):
    """A closed square pyramid (a quad and four triangles: faces of two sizes) and a loose edge."""
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 0.5 1\nv 3 3 3\nv 4 4 4\n"
                    "f 1 4 3 2\nf 1 2 5\nf 2 3 5\nf 3 4 5\nf 4 1 5\nl 6 7\n")


@needs_bpy
@pytest.mark.parametrize("fmt, by", [("ply", 1), ("ply", -1), ("ply", -101), ("obj", -1), ("obj", 10)])
def test_a_short_write_of_the_exporter_is_refused(tmp_path, inputs, fmt, by):
    """A full disk: Blender's exporters leave a truncated PLY or an empty OBJ and say nothing."""
    pyramid_with_a_loose_edge(tmp_path / "pyramid.obj")
    out = tmp_path / "out"
    args = [tmp_path / "pyramid.obj", inputs / "ball.obj", "--out", out, "--format", "ply,obj", "-q",
            "--step", "curvature"]
    proc = run_batch(*args)
    assert proc.returncode == 0, proc.stderr  # (faces of two sizes, a loose edge: the whole files pass)
    shutil.rmtree(out)
    proc = subprocess.run([sys.executable, "-c", SHORT_WRITE, SCRIPT, *map(str, args)], capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, SHORT_FORMAT=fmt, SHORT_BY=str(by)))
    assert proc.returncode == EXIT_FAILED, (proc.stdout, proc.stderr)
    [error] = [line for line in proc.stderr.splitlines() if "loose edge" not in line]
    assert error.startswith(f"lapis_batch: error: cannot write {out / ('pyramid.' + fmt)}: Blender's {fmt.upper()} "
                            "exporter wrote ") and error.endswith(" (disk full?)"), error
    assert "lapis-tmp" not in error and "Traceback" not in proc.stderr
    assert no_files(out)


@needs_bpy
@pytest.mark.parametrize("mode", [[], ["-j", "2"]], ids=["one process", "jobs"])
def test_obj_vertices_no_face_uses_are_dropped_with_a_warning(tmp_path, inputs, mode):
    """Blender's OBJ importer drops them and numbers the rest anew: the rows of the outputs are
    no longer the file's vertex numbers (a PLY keeps them)."""
    import json

    lines = (inputs / "ball.obj").read_text().splitlines()
    faces = [" ".join(["f"] + [str(int(k) + 2) for k in line.split()[1:]]) for line in lines if line.startswith("f ")]
    (tmp_path / "spare.obj").write_text("\n".join(["v 9 9 9", "v 8 8 8"] + [line for line in lines if line.startswith("v ")]
                                                  + faces) + "\n")
    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = run_batch(tmp_path / "spare.obj", inputs / "ball.obj", "--out", out, "--values", "npy", "-q",
                     "--report", report, *mode)
    assert proc.returncode == 0, proc.stderr
    warning = (f"lapis_batch: warning: {tmp_path / 'spare.obj'}: 2 vertices used by no face or edge were dropped by "
               "Blender's OBJ importer: output rows follow the imported vertices, not the file's vertex numbers")
    assert proc.stderr.splitlines() == [warning]
    assert len(np.load(out / "spare.positions.npy")) == len(np.load(out / "ball.positions.npy"))
    data = json.loads(report.read_text())
    assert data["warnings"] == [warning]
    assert [r.get("dropped_vertices") for r in data["inputs"]] == [2, None]


@needs_bpy
def test_obj_objects_that_share_vertices_count_a_dropped_vertex_once(tmp_path):
    """OBJ numbers its vertices across the file, and Blender gives each object a copy of those its
    faces use: the file's vertices less the imported ones counted shared ones twice (here 0, not 1)."""
    import json

    (tmp_path / "pair.obj").write_text("o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 5 5 5\nf 1 2 3\no B\nf 2 4 3\n")
    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = run_batch(tmp_path / "pair.obj", "--out", out, "--values", "npy", "-q", "--report", report)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines() == [
        f"lapis_batch: warning: {tmp_path / 'pair.obj'}: 1 vertex used by no face or edge was dropped by "
        "Blender's OBJ importer: output rows follow the imported vertices, not the file's vertex numbers"]
    assert [len(np.load(out / f"pair.{name}.positions.npy")) for name in "AB"] == [3, 3]
    assert json.loads(report.read_text())["inputs"][0]["dropped_vertices"] == 1


#: OBJ files of several objects, for what Blender's importer keeps of them: the corners of a
#: face or polyline up to the first that is not a vertex read yet (a forward one, 0, out of
#: range), relative numbers, v/vt/vn corners, a face continued on the next line, an object of
#: vertices only, an object name used twice; lines indented with spaces, tabs or other control
#: bytes, a CRLF file, "o" with no name (after a blank: a new object; alone on its line: no object
#: line at all, to the importer).
OBJ_USES = [
    "o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 5 5 5\nf 1 2 3\no B\nf 2 4 3\n",
    "o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 2 3 5\no B\nv 1 1 0\nv 5 5 5\nv 6 6 6\nf 99 1 2\nf 4 0 1\n"
    "f -1 -4 -5\n",
    "o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 5 5 5\nv 6 6 6\nv 7 7 7\nf 1/1/1 2//2 3\no B\nl 4 99 5\n"
    "l 2 3 99\nl 6\no C\nl 99 7\nf 1 \\\n 3 4\n",
    "o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\no B\nv 1 1 0\nv 5 5 5\no A\nf 1 2 4\nf 3 2 1\n",
    "  o A\n  v 0 0 0\n\tv 1 0 0\nv 0 1 0\nv 5 5 5\n\x0bf 1 2 3\n \t o B\nv 1 1 0\n  f 2 3 5\n\t l 4 2\nf\x0b3 2 1\n",
    "o A\r\nv 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nv 1 1 0\r\nf 1 2 3\r\no\r\nf 2 4 3\r\n\r\n  o\t\r\nl 1 4\r\n",
    "o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\no \nf 2 4 3\no\nf 1 2 4\n  o\nf 4 3 1\n",
]

#: Prints, for each OBJ named, the vertices of its objects in all, and of the objects read as one.
OBJ_IMPORTS = textwrap.dedent("""
    import sys
    import bpy
    for path in sys.argv[1:]:
        counts = []
        for split in (True, False):
            bpy.ops.wm.read_factory_settings(use_empty=True)
            bpy.ops.wm.obj_import(filepath=path, use_split_objects=split)
            counts.append(sum(len(o.data.vertices) for o in bpy.data.objects if o.type == "MESH"))
        print("counts", *counts)
""")


@needs_bpy
def test_obj_vertex_uses_are_those_of_blenders_importer(tmp_path):
    paths = []
    for k, text in enumerate(OBJ_USES):
        paths.append(tmp_path / f"{k}.obj")
        paths[-1].write_text(text)
    proc = subprocess.run([sys.executable, "-c", OBJ_IMPORTS, *map(str, paths)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    blender = [tuple(map(int, line.split()[1:])) for line in proc.stdout.splitlines() if line.startswith("counts ")]
    assert [lapisbatch.inputs.obj_vertex_uses(str(path)) for path in paths] == blender
    assert blender[0] == (6, 4)  # (the first: two objects share two vertices)
    assert blender[4:] == [(8, 5), (8, 4), (7, 4)]  # (the indented lines, the objects without a name count)


NONFINITE = "2 vertices with NaN or infinite coordinates (Blender's importer would read them as 0): fix them first"


def broken_sphere():
    """The sphere with one NaN and one infinite coordinate, in two vertices."""
    V, F = sphere()
    V[5, 0], V[9, 2] = np.nan, np.inf
    return V, F


NONFINITE_WRITERS = {
    "obj": lambda p, V, F: write_obj(p, V, F),
    "ply ascii": lambda p, V, F: write_ply_ascii(p, V, F),
    "ply little-endian": lambda p, V, F: write_ply_binary(p, V, F, "<"),
    "ply big-endian": lambda p, V, F: write_ply_binary(p, V, F, ">"),
    "stl binary": lambda p, V, F: write_stl(p, V, F),
    "stl ascii": lambda p, V, F: write_stl_ascii(p, V, F),
}


@pytest.mark.parametrize("kind", NONFINITE_WRITERS)
def test_nonfinite_vertices_in_each_format(tmp_path, kind):
    path = tmp_path / f"mesh.{kind.split()[0]}"
    NONFINITE_WRITERS[kind](path, *sphere())
    assert lapisbatch.inputs.nonfinite_vertices(str(path)) == 0
    NONFINITE_WRITERS[kind](path, *broken_sphere())
    assert lapisbatch.inputs.nonfinite_vertices(str(path)) == 2  # (STL: each once, not once per triangle)


def test_nonfinite_vertices_spellings_and_layouts(tmp_path):
    V, F = sphere()
    scan = lambda name: lapisbatch.inputs.nonfinite_vertices(str(tmp_path / name))  # noqa: E731
    lines = ["v 1 2 3", "vn nan 0 1", "vt inf 0", "# inf nan", "o nan_and_infinity", "v NaN 0 0", "v 0 -Infinity 0",
             "v 1e39 0 0", "v 0 0 -1E+400", "v 3.4e38 1e-300 -2.5e3", "v 1 2 3 nan", "f 1 2 3"]
    (tmp_path / "spellings.obj").write_text("\n".join(lines) + "\n")
    assert scan("spellings.obj") == 4  # too large for float32 is infinite too; a 4th number (w) is no coordinate
    (tmp_path / "first.obj").write_text("v nan 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n")
    assert scan("first.obj") == 1
    # Indented vertex lines are read by Blender's importer (a NaN there as 0): scanned too, and counted.
    found = {}
    (tmp_path / "indented.obj").write_text("  v inf 0 0\nv 1 0 0\n\tv 0 nan 0\n \x0cv 0 0 1\n  vn nan 0 0\nf 1 2 3\n")
    assert lapisbatch.inputs.nonfinite_vertices(str(tmp_path / "indented.obj"), found) == 2
    assert found["vertices"] == 4
    exponents = V.copy()
    exponents[7] = np.nan
    with open(tmp_path / "exponents.obj", "w") as f:
        f.writelines(f"v {x:.6e} {y:.6e} {z:.6e}\n" for x, y, z in exponents)
    assert scan("exponents.obj") == 1
    # Fixed-size elements ahead of the vertices are skipped over.
    write_ply_binary(tmp_path / "before.ply", *broken_sphere(), before=[("camera", [1.0, np.nan]), ("tag", [2.0])])
    assert scan("before.ply") == 2
    ascii_before = (tmp_path / "ball.ply")
    write_ply_ascii(ascii_before, *broken_sphere())
    text = ascii_before.read_text().replace("element vertex", "element camera 1\nproperty float nan\nelement vertex")
    (tmp_path / "before_ascii.ply").write_text(text.replace("end_header\n", "end_header\nnan\n"))
    assert scan("before_ascii.ply") == 2
    # Layouts this reader does not know: no answer (the import goes ahead unchecked), never a false alarm.
    header = "ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
    (tmp_path / "list_first.ply").write_bytes((header + "element vertex 1\nproperty float x\nproperty float y\n"
                                              "property float z\nend_header\n").encode() + bytes(25))
    assert scan("list_first.ply") is None
    (tmp_path / "no_z.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                       "property float y\nend_header\nnan 0\n")
    assert scan("no_z.ply") is None
    (tmp_path / "short.ply").write_bytes(b"ply\nformat binary_big_endian 1.0\nelement vertex 9\nproperty float x\n"
                                         b"property float y\nproperty float z\nend_header\n" + bytes(12))
    assert scan("short.ply") is None
    (tmp_path / "garbage.ply").write_bytes(b"not a ply file\n" + bytes(range(256)))
    assert scan("garbage.ply") is None
    (tmp_path / "odd.stl").write_bytes(b"\0" * 80 + struct.pack("<I", 5) + bytes(10))
    assert scan("odd.stl") is None
    (tmp_path / "empty.obj").write_text("")
    assert scan("empty.obj") == 0


def test_nonfinite_vertices_no_false_alarm_on_the_data_files():
    for path in sorted(glob.glob(os.path.join(REPO_ROOT, "data", "*"))):
        if path.endswith((".obj", ".ply", ".stl")):
            assert lapisbatch.inputs.nonfinite_vertices(path) == 0, path


@needs_bpy
@pytest.mark.parametrize("kind", NONFINITE_WRITERS)
def test_nan_coordinates_in_a_mesh_file_are_refused(tmp_path, inputs, kind):
    """Blender's importers would make them 0, and the run would measure a corrupted mesh."""
    path = tmp_path / f"broken.{kind.split()[0]}"
    NONFINITE_WRITERS[kind](path, *broken_sphere())
    out = tmp_path / "out"
    proc = run_batch(path, "--out", out, "--step", "curvature")
    assert_failed(proc, EXIT_FAILED, f"{path}: {NONFINITE}")
    assert no_files(out)
    if kind == "obj":  # with --keep-going: FAILED, and the others are written
        proc = run_batch(inputs / "ball.ply", path, "-k", "--out", out, "--step", "curvature")
        assert_failed(proc, EXIT_FAILED, f"{path}: {NONFINITE}")
        assert os.listdir(out) == ["ball.ply"] and "lapis: 1 ok, 1 FAILED" in proc.stdout


# --------------------------------------------------------------------------- outputs of two inputs under one name

TWO_TETRAHEDRA = "o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n" \
                 "o B\nv 3 0 0\nv 4 0 0\nv 3 1 0\nv 3 0 1\nf 5 7 6\nf 5 6 8\nf 5 8 7\nf 6 7 8\n"


def test_a_save_label_that_makes_another_inputs_name_is_a_usage_error(tmp_path):
    for name in ("two.ply", "two.A.stl"):
        (tmp_path / name).write_text("x")
    with pytest.raises(BatchError, match=r"inputs .*two.ply and .*two.A.stl would both write .*two.A.ply") as error:
        parse_args([str(tmp_path / "two.ply"), str(tmp_path / "two.A.stl"), "--out", str(tmp_path / "o"),
                    "--step", "save:A", "--step", "smooth"])
    assert error.value.code == EXIT_USAGE
    # An OBJ may hold several objects, each its own PLY: two.A.ply is then not its name.
    (tmp_path / "two.obj").write_text("x")
    parse_args([str(tmp_path / "two.obj"), str(tmp_path / "two.A.stl"), "--out", str(tmp_path / "o"),
                "--step", "save:A", "--step", "smooth"])


@needs_bpy
@pytest.mark.parametrize("options", [[], ["-k"], ["--jobs", "2"]])
def test_an_objects_output_never_overwrites_another_inputs(tmp_path, inputs, options):
    coll = tmp_path / "coll"
    coll.mkdir()
    (coll / "two.obj").write_text(TWO_TETRAHEDRA)
    shutil.copy(inputs / "ball.stl", coll / "two.A.stl")  # its result is two.A.ply, as two.obj's object A
    out = tmp_path / "o24"
    proc = run_batch(coll, "--out", out, *options, "--step", "curvature")
    first, later = coll / "two.A.stl", coll / "two.obj"
    if "--jobs" in options and "two.obj: its output" not in proc.stderr:
        first, later = later, first  # (two workers: the input that writes it first keeps it)
    message = f"{later}: its output {out / 'two.A.ply'} would also be {first}'s output"
    assert_failed(proc, EXIT_FAILED, message)
    assert "earlier run" not in proc.stderr  # (the file is this run's)
    if not options:
        assert no_files(out)  # all or nothing
        return
    # One input's file, nothing of the other.
    assert listing(out) == (["two.A.ply"] if first.suffix == ".stl" else ["two.A.ply", "two.B.ply"])
    assert len(read_ply(out / "two.A.ply")) == (len(sphere()[0]) if first.suffix == ".stl" else 4)
    assert "two.A.ply, two.A.ply" not in proc.stdout


#: two.obj: object A a tetrahedron, object B loose edges (the operators refuse it: no faces).
TETRAHEDRON_AND_EDGES = "o A\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n" \
                        "o B\nv 5 0 0\nv 6 0 0\nv 5 1 0\nl 5 6\nl 6 7\n"


@needs_bpy
def test_a_failed_input_gives_back_the_names_of_its_outputs(tmp_path, inputs):
    # two.obj stages two.s.A.ply at save:s, then fails at step 2; two.s.A.stl writes two.s.A.ply.
    coll = tmp_path / "coll"
    coll.mkdir()
    (coll / "two.obj").write_text(TETRAHEDRON_AND_EDGES)
    shutil.copy(inputs / "ball.stl", coll / "two.s.A.stl")
    out = tmp_path / "o"
    proc = run_batch(coll / "two.obj", coll / "two.s.A.stl", "--out", out, "-k", "-s", "save:s", "-s", "curvature")
    assert_failed(proc, EXIT_FAILED, f"{coll / 'two.obj'}: step 2 (curvature", "'B' has no faces")
    assert listing(out) == ["two.s.A.ply", "two.s.A.s.ply"]  # (two.s.A.stl failed too, for nothing)
    assert len(read_ply(out / "two.s.A.ply")) == len(sphere()[0])


def test_claims_of_a_failed_input_are_given_back_to_the_other_workers(tmp_path):
    """--jobs workers share their claims as files: two Claims on one folder are two workers."""
    folder = str(tmp_path / "claims")
    first, second = lapisbatch.outputs.Claims(folder), lapisbatch.outputs.Claims(folder)
    target = str(tmp_path / "o" / "two.s.A.ply")
    outputs = lapisbatch.outputs.Outputs(first)
    outputs.stage([(target, lambda tmp: open(tmp, "w").close())], "two.obj")
    with pytest.raises(BatchError, match="would also be two.obj's output"):
        second.claim(target, "two.s.A.stl")
    outputs.discard()  # two.obj failed
    assert os.listdir(folder) == []
    second.claim(target, "two.s.A.stl")
    with pytest.raises(BatchError, match="would also be two.s.A.stl's output"):
        first.claim(target, "other.obj")
    outputs = lapisbatch.outputs.Outputs(second)  # a committed input keeps its claims
    outputs.stage([(target + ".csv", lambda tmp: open(tmp, "w").close())], "two.s.A.stl")
    outputs.commit(lambda line: None)
    outputs.discard()
    with pytest.raises(BatchError, match="would also be two.s.A.stl's output"):
        first.claim(target + ".csv", "other.obj")
    # A worker that dies holding claims: the parent gives them back with its temporary files.
    dead = lapisbatch.outputs.Claims(folder)
    dead.claim(str(tmp_path / "o" / "crash.ply"), "crash.obj")
    pool = lapisbatch.jobs.WorkerPool(parse_args([str(tmp_path / "crash.obj"), "--out", str(tmp_path / "o")]), 2, None)
    pool.job_dir = str(tmp_path)
    pool._clean_after_crash(999999999, Input("crash.obj"))
    first.claim(str(tmp_path / "o" / "crash.ply"), "other.obj")
    assert len(os.listdir(folder)) == 3  # two.s.A.ply, its .csv, crash.ply (now other.obj's)


class FakeWorker:
    """A --jobs worker process that never does any work: what the parent sends it and whether
    it was stopped. ``on_start`` runs as the parent starts it (in the parent's slot thread)."""

    on_start = None
    started = []

    def __init__(self, *args, **kwargs):
        self.pid, self.sent, self.code, self.born = 999999999, [], None, time.monotonic()
        self.stdin = self
        FakeWorker.started.append(self)
        if FakeWorker.on_start:
            FakeWorker.on_start()

    def write(self, text):
        self.sent.append(text)

    def flush(self):
        pass

    def close(self):
        if self.code is None:
            self.code = 0

    def terminate(self):
        self.code = -signal.SIGTERM

    kill = terminate

    def poll(self):
        if self.code is None and time.monotonic() - self.born > 3:  # (never left running: a failed test ends)
            self.code = 1
        return self.code

    def wait(self, timeout=None):
        while self.poll() is None:
            time.sleep(0.01)
        return self.code


def _run_interrupted(pool, monkeypatch):
    """``pool.run`` of two inputs on :class:`FakeWorker` processes, with the run's own SIGINT
    handler, until a Ctrl-C the test makes stops it (KeyboardInterrupt)."""
    monkeypatch.setattr(lapisbatch.jobs.subprocess, "Popen", FakeWorker)
    monkeypatch.setattr(lapisbatch.signals, "_signalled", None)  # (what the run's handler sets)
    monkeypatch.setattr(lapisbatch.report, "_in_progress", set())
    previous = signal.signal(signal.SIGINT, lapisbatch.signals._stop_on)
    try:
        with pytest.raises(KeyboardInterrupt):
            pool.run([0, 1], [None, None])
    finally:
        signal.signal(signal.SIGINT, previous)
    assert lapisbatch.signals._signalled == signal.SIGINT


def test_a_jobs_run_stopped_while_a_worker_starts_gives_it_no_input(tmp_path, monkeypatch):
    """A worker started (for the next input) while the run was being stopped was not among those
    the run stopped: it was sent that input, and the run exited while it went on to write it. And
    the run waits for its slots to end once stopped (it looks for what their workers started)."""
    import _thread

    names = [str(tmp_path / name) for name in ("a.obj", "b.obj")]
    for name in names:
        open(name, "w").close()
    pool = lapisbatch.jobs.WorkerPool(parse_args([*names, "--out", str(tmp_path / "o")]), 1, lambda line: None)

    def stop_the_run():  # (a Ctrl-C as the worker starts; it is done once the run has stopped the others)
        _thread.interrupt_main()
        deadline = time.monotonic() + 3
        while pool.pending and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)  # (the run waits for this slot: on Python 3.11 a Thread.join did not, once interrupted)

    monkeypatch.setattr(FakeWorker, "on_start", staticmethod(stop_the_run))
    monkeypatch.setattr(FakeWorker, "started", [])
    start = time.monotonic()
    _run_interrupted(pool, monkeypatch)
    [worker] = FakeWorker.started
    assert worker.sent == [] and worker.code == -signal.SIGTERM
    assert time.monotonic() - start < 2 and lapisbatch.report._in_progress == set()


def test_a_second_ctrl_c_while_a_jobs_run_stops_lets_it_finish_its_clean_up(tmp_path, monkeypatch):
    """A Ctrl-C as the run stops its first worker, and another as it removes its job folder: the
    first cut the stopping short (the second worker was left at work, and went on to write its
    input after the run had said it was interrupted), the other left the job folder. Both wait
    now until the clean-up is done, and the run ends as interrupted (KeyboardInterrupt: 130)."""
    import _thread
    import threading

    names = [str(tmp_path / name) for name in ("a.obj", "b.obj")]
    for name in names:
        open(name, "w").close()
    pool = lapisbatch.jobs.WorkerPool(parse_args([*names, "--out", str(tmp_path / "o")]), 2, lambda line: None)
    terminated, removed = [], []

    def terminate(self):  # (the first worker stopped: Ctrl-C again)
        if not terminated:
            _thread.interrupt_main()
            time.sleep(0.05)  # (the handler runs in this thread: before the next worker is stopped)
        terminated.append(self)
        self.code = -signal.SIGTERM

    real_rmtree = shutil.rmtree

    def rmtree(path, **kwargs):  # (and once more as the job folder goes)
        _thread.interrupt_main()
        time.sleep(0.05)
        removed.append(path)
        return real_rmtree(path, **kwargs)

    def ctrl_c_once_both_work():
        deadline = time.monotonic() + 3
        while len(pool.procs) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        _thread.interrupt_main()

    monkeypatch.setattr(FakeWorker, "started", [])
    monkeypatch.setattr(FakeWorker, "terminate", terminate)
    monkeypatch.setattr(lapisbatch.jobs.shutil, "rmtree", rmtree)
    threading.Thread(target=ctrl_c_once_both_work, daemon=True).start()
    _run_interrupted(pool, monkeypatch)
    assert lapisbatch.signals._held is None and lapisbatch.signals._deferred is None
    assert not signal.pthread_sigmask(signal.SIG_BLOCK, []) & {signal.SIGTERM, signal.SIGINT}
    assert len(FakeWorker.started) == 2 and sorted(map(id, terminated)) == sorted(map(id, FakeWorker.started))
    assert removed == [pool.job_dir] and not os.path.exists(pool.job_dir)
    assert not os.path.exists(tmp_path / "o")


def test_a_signal_while_a_stopped_run_ends_leaves_its_exit_code_and_report(tmp_path, monkeypatch, capsys):
    """A second Ctrl-C as a stopped run tells so and writes its --report escaped main: a
    traceback, the report left saying 'running', an exit code not 130."""
    import _thread
    import json

    def stopped_run(plan):
        lapisbatch.signals._signalled = signal.SIGINT
        raise KeyboardInterrupt

    real_write = lapisbatch.main.write_report

    def write_report(path, code, status="finished"):
        if code is not None:
            _thread.interrupt_main()
            time.sleep(0.05)
        return real_write(path, code, status)

    open(tmp_path / "a.obj", "w").close()
    monkeypatch.setattr(lapisbatch.main, "run", stopped_run)
    monkeypatch.setattr(lapisbatch.main, "write_report", write_report)
    monkeypatch.setattr(lapisbatch.outputs, "_files_written", [])  # (other tests' commits in this process)
    monkeypatch.setattr(lapisbatch.signals, "_signalled", None)
    monkeypatch.setattr(lapisbatch.report, "_report", None)
    previous = [signal.getsignal(signum) for signum in (signal.SIGTERM, signal.SIGINT)]
    try:
        code = lapisbatch.main.main([str(tmp_path / "a.obj"), "--report", str(tmp_path / "run.json")])
    except KeyboardInterrupt:  # (not through to pytest, which would stop the whole session)
        pytest.fail("the second Ctrl-C went through main")
    finally:
        for signum, handler in zip((signal.SIGTERM, signal.SIGINT), previous):
            signal.signal(signum, handler)
    assert code == 130
    assert capsys.readouterr().err == "lapis_batch: interrupted (nothing of the unfinished work was written)\n"
    report = json.loads((tmp_path / "run.json").read_text())
    assert (report["status"], report["exit_code"]) == ("finished", 130)
    assert lapisbatch.signals._held is None and lapisbatch.signals._deferred is None


# --------------------------------------------------------------------------- coordinates through OBJ outputs

def obj_vertices(path):
    with open(path) as f:
        return np.array([[float(x) for x in line.split()[1:4]] for line in f if line.startswith("v ")])


@needs_bpy
@pytest.mark.parametrize("fmt", ["ply", "stl"])
def test_an_obj_output_of_a_ply_or_stl_input_keeps_its_coordinates(tmp_path, inputs, fmt):
    out = tmp_path / "o"
    proc = run_batch(inputs / f"ball.{fmt}", "--out", out / "ball.obj", "--values", "csv")
    assert proc.returncode == 0, proc.stderr
    V = sphere()[0]
    written = obj_vertices(out / "ball.obj")
    assert len(written) == len(V)
    # (the STL importer welds and reorders: each written point is an input point, to OBJ's 6 decimals)
    nearest = np.linalg.norm(written[:, None, :] - V[None, :, :], axis=2).min(axis=1)
    assert nearest.max() < 2e-6
    csv = np.genfromtxt(out / "ball.csv", delimiter=",", names=True)
    np.testing.assert_allclose(np.column_stack([csv["x"], csv["y"], csv["z"]]), written, atol=1e-6)


@needs_bpy
def test_an_obj_input_is_turned_z_up_exactly_and_back_in_an_obj_output(tmp_path):
    (tmp_path / "t.obj").write_text("v 0 0 1\nv 1 0 0\nv 0 1 0\nv 0.1 0.2 0.3\nf 1 2 3\nf 1 2 4\n")
    proc = run_batch(tmp_path / "t.obj", "--out", tmp_path / "o" / "t.obj", "--values", "csv")
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_array_equal(obj_vertices(tmp_path / "o" / "t.obj"),
                                  [[0, 0, 1], [1, 0, 0], [0, 1, 0], [0.1, 0.2, 0.3]])
    csv = np.genfromtxt(tmp_path / "o" / "t.csv", delimiter=",", names=True)
    xyz = np.column_stack([csv["x"], csv["y"], csv["z"]])
    # Z-up (x, -z, y) with no rounding noise: the 90-degree turn used to leave 7.5e-08 for 0.
    np.testing.assert_array_equal(xyz[:3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(xyz[3], [0.1, -0.3, 0.2], rtol=1e-7)


def test_help_and_a_note_say_an_obj_keeps_6_decimals(capsys, tmp_path, monkeypatch):
    assert lapis_batch.main(["--help"]) == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "an OBJ keeps 6 decimals of each coordinate" in help_text
    assert "PLY, .npy and .csv keep the float32 positions exactly" in help_text
    lines = []
    monkeypatch.setattr(lapisbatch.runs, "run_transaction", lambda plan: 0)
    monkeypatch.setattr(lapisbatch.runs, "_logger", lambda plan: lines.append)
    (tmp_path / "a.ply").write_text("x")
    lapisbatch.runs.run(parse_args([str(tmp_path / "a.ply"), "--out", str(tmp_path / "a.obj"), "--step", "smooth"]))
    assert lines == ["lapis: note: OBJ outputs keep 6 decimals per coordinate, the values beside them "
                     "describe the float32 positions (PLY keeps those exactly)"]
    lines.clear()
    lapisbatch.runs.run(parse_args([str(tmp_path / "a.ply"), "--out", str(tmp_path / "b.ply"), "--step", "smooth"]))
    assert lines == []


@needs_bpy
def test_values_with_modifiers_are_written_beside_the_positions_with_modifiers(tmp_path, inputs):
    # Displace moves the radius-2 sphere out to radius 3: values measured there go with those positions.
    out = tmp_path / "out"
    proc = run_batch(inputs / "displaced.blend", "--out", out, "--format", "ply,obj", "--values", "npy,csv",
                     "--step", "curvature:mean,use_evaluated=1", "--step", "principal:use_evaluated=1")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    radius = {
        "ply": np.linalg.norm(np.column_stack([read_ply(out / "displaced.ply")[c] for c in "xyz"]), axis=1),
        "obj": np.linalg.norm(obj_vertices(out / "displaced.obj"), axis=1),
        "npy": np.linalg.norm(np.load(out / "displaced.positions.npy"), axis=1),
    }
    for kind, r in radius.items():
        np.testing.assert_allclose(r, 3.0, rtol=3e-5, err_msg=kind)  # (vertex normals are nearly radial)
    np.testing.assert_array_equal(radius["ply"], radius["npy"])
    assert np.median(np.load(out / "displaced.mean_curvature.npy")) == pytest.approx(1 / 3, rel=0.03)
    # Values of both kinds in one output: said on stderr, the base mesh written.
    out2 = tmp_path / "mixed"
    proc = run_batch(inputs / "displaced.blend", "--out", out2, "--values", "npy",
                     "--step", "curvature:mean,use_evaluated=1", "--step", "curvature:gaussian")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines()[-1:] == [  # (after the operator's 'has modifiers' for gaussian)
        f"lapis_batch: warning: {inputs / 'displaced.blend'}: mean_curvature describe the evaluated mesh "
        "(use_evaluated=1: its modifiers and shape keys applied) but gaussian_curvature the base mesh; the "
        "positions written are the base mesh's (compute all with the same use_evaluated, or save between them)"]
    np.testing.assert_allclose(np.linalg.norm(np.load(out2 / "displaced.positions.npy"), axis=1), 2.0, rtol=1e-5)


SHAPE_KEY_FIXTURE = textwrap.dedent("""
    import sys
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0)
    ball = bpy.context.object
    ball.name = "Ball"
    ball.shape_key_add(name="Basis")
    big = ball.shape_key_add(name="Big", from_mix=False)
    for point in big.data:
        point.co = point.co * 2.0
    big.value = 1.0  # the evaluated mesh: radius 2; no modifiers
    bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
""")


@needs_bpy
def test_values_of_a_shape_keyed_mesh_are_written_beside_its_evaluated_positions(tmp_path):
    make_fixture(SHAPE_KEY_FIXTURE, tmp_path / "keyed.blend")
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "keyed.blend", "--out", out, "--format", "ply,obj", "--values", "npy", "-q",
                     "--step", "curvature:mean,use_evaluated=1")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == [  # (not 'Lapis used the basis shape')
        f"lapis_batch: warning: {tmp_path / 'keyed.blend'}: 'Ball' has shape keys: Lapis used the evaluated mesh, "
        "the shape keys mixed in at their values (use_evaluated)"]
    H = np.median(np.load(out / "keyed.mean_curvature.npy"))
    assert H == pytest.approx(1 / 2, rel=0.03)  # measured on the keyed shape, radius 2
    radius = {
        "ply": np.linalg.norm(np.column_stack([read_ply(out / "keyed.ply")[c] for c in "xyz"]), axis=1),
        "obj": np.linalg.norm(obj_vertices(out / "keyed.obj"), axis=1),
        "npy": np.linalg.norm(np.load(out / "keyed.positions.npy"), axis=1),
    }
    for kind, r in radius.items():
        np.testing.assert_allclose(r, 2.0, rtol=1e-5, err_msg=kind)  # (was 1: the basis shape)
    # Without use_evaluated the basis shape is measured, and written.
    proc = run_batch(tmp_path / "keyed.blend", "--out", tmp_path / "base", "--values", "npy", "-q",
                     "--step", "curvature:mean")
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_allclose(np.linalg.norm(np.load(tmp_path / "base" / "keyed.positions.npy"), axis=1), 1.0,
                               rtol=1e-5)
    assert np.median(np.load(tmp_path / "base" / "keyed.mean_curvature.npy")) == pytest.approx(1.0, rel=0.03)


# --------------------------------------------------------------------------- apply scale: children, animation

SCALE_FIXTURES = textwrap.dedent("""
    import sys
    import bpy
    folder = sys.argv[1]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0)
    ball = bpy.context.object
    ball.name = "Ball"
    ball.scale = (2.0, 2.0, 2.0)
    bpy.ops.object.empty_add(location=(0.0, 0.0, 0.0))
    empty = bpy.context.object
    empty.name = "Marker"
    empty.parent = ball
    empty.location = (1.0, 0.0, 0.0)  # world (2, 0, 0)
    bpy.ops.curve.primitive_bezier_curve_add()
    curve = bpy.context.object
    curve.name = "Path"
    curve.parent = ball  # world scale 2
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/children.blend")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0)
    ball = bpy.context.object
    ball.name = "Pulse"
    ball.scale = (2.0, 2.0, 2.0)
    ball.keyframe_insert("scale", frame=1)
    bpy.ops.wm.save_as_mainfile(filepath=folder + "/animated.blend")
""")

PROBE_WORLD = textwrap.dedent("""
    import sys
    import bpy
    import numpy as np
    bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
    bpy.context.scene.frame_set(1)
    for name in sys.argv[2:]:
        obj = bpy.data.objects[name]
        w = obj.matrix_world
        co = np.array([w @ v.co for v in obj.data.vertices]) if obj.type == "MESH" else np.zeros((1, 3))
        print(name, *np.round(w.translation, 6), *np.round(w.to_scale(), 6),
              round(float(np.linalg.norm(co, axis=1).max()), 5))
""")


@needs_bpy
def test_apply_scale_keeps_children_in_place_and_leaves_an_animated_scale(tmp_path):
    make_fixture(SCALE_FIXTURES, tmp_path)
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "children.blend", "--out", out, "--format", "blend", "--values", "npy",
                     "--step", "curvature:mean")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert np.median(np.load(out / "children.mean_curvature.npy")) == pytest.approx(0.5, rel=0.05)  # radius 2
    probe = subprocess.run([sys.executable, "-c", PROBE_WORLD, str(out / "children.blend"), "Ball", "Marker", "Path"],
                           capture_output=True, text=True, timeout=120)
    rows = {line.split()[0]: [float(x) for x in line.split()[1:]] for line in probe.stdout.splitlines()
            if line.split()[:1] in (["Ball"], ["Marker"], ["Path"])}
    assert rows["Ball"][:6] == [0, 0, 0, 1, 1, 1] and rows["Ball"][6] == pytest.approx(2.0, rel=1e-5)
    assert rows["Marker"][:3] == [2, 0, 0], probe.stdout + probe.stderr  # was (1, 0, 0)
    assert rows["Path"][3:6] == [2, 2, 2], probe.stdout + probe.stderr   # was 1
    # An animated scale is not baked into the mesh (the animation would scale it again: radius 4).
    proc = run_batch(tmp_path / "animated.blend", "--out", out, "--format", "blend", "--step", "curvature:mean")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"lapis_batch: warning: {tmp_path / 'animated.blend'}: 'Pulse': its scale is animated, so it is not "
        "applied to the mesh: its values describe the mesh at scale 1, its outputs are at its world scale"]
    probe = subprocess.run([sys.executable, "-c", PROBE_WORLD, str(out / "animated.blend"), "Pulse"],
                           capture_output=True, text=True, timeout=120)
    row = [line for line in probe.stdout.splitlines() if line.startswith("Pulse ")]
    assert row and float(row[0].split()[-1]) == pytest.approx(2.0, rel=1e-5), probe.stdout + probe.stderr


PARENT_TYPES_FIXTURE = textwrap.dedent("""
    import sys
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0)
    ball = bpy.context.object
    ball.name = "Ball"
    ball.scale = (2.0, 1.0, 3.0)
    ball.rotation_euler = (0.3, 0.0, 0.7)
    for name, kind, verts in (("OnVertex", "VERTEX", (5, 0, 0)), ("OnTriangle", "VERTEX_3", (0, 1, 2)),
                              ("OnObject", "OBJECT", (0, 0, 0))):
        empty = bpy.data.objects.new(name, None)
        bpy.context.scene.collection.objects.link(empty)
        empty.parent = ball
        empty.parent_type = kind
        empty.parent_vertices = verts
        empty.location = (1.0, 0.0, 0.0)
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    cube = bpy.context.object
    cube.name = "CubeOnVertex"  # a scaled mesh on a vertex of a scaled mesh: both applied
    cube.parent = ball
    cube.parent_type = "VERTEX"
    cube.parent_vertices = (7, 0, 0)
    cube.scale = (1.0, 2.0, 1.0)
    bpy.context.view_layer.update()
    bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
""")

PROBE_MATRICES = textwrap.dedent("""
    import sys
    import bpy
    import numpy as np
    bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
    bpy.context.view_layer.update()
    for obj in sorted(bpy.data.objects, key=lambda o: o.name):
        print("M", obj.name, *np.array(obj.matrix_world).ravel())
""")


@needs_bpy
def test_apply_scale_keeps_children_of_every_parent_type_in_place(tmp_path):
    """A VERTEX parent gives its child only its vertex's world position (which stays), a VERTEX_3
    parent its world matrix turned to its triangle: the child's parent inverse takes up what
    changes, and only that (a vertex child of a mesh scaled x2 moved by 1 and doubled in scale)."""
    make_fixture(PARENT_TYPES_FIXTURE, tmp_path / "parents.blend")
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "parents.blend", "--out", out, "--format", "blend", "-q")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr

    def matrices(path):
        probe = subprocess.run([sys.executable, "-c", PROBE_MATRICES, str(path)], capture_output=True, text=True,
                               timeout=120)
        return {line.split()[1]: np.array([float(x) for x in line.split()[2:]]).reshape(4, 4)
                for line in probe.stdout.splitlines() if line.startswith("M ")}

    before, after = matrices(tmp_path / "parents.blend"), matrices(out / "parents.blend")
    assert sorted(after) == sorted(before)  # (the probes are gone)
    for name in ("OnVertex", "OnTriangle", "OnObject"):
        np.testing.assert_allclose(after[name], before[name], atol=2e-5, err_msg=name)
    for name in ("Ball", "CubeOnVertex"):  # the meshes: same place, their scale now in the vertices
        np.testing.assert_allclose(after[name][:3, 3], before[name][:3, 3], atol=2e-5, err_msg=name)
        np.testing.assert_allclose(np.linalg.svd(after[name][:3, :3])[1], 1.0, atol=1e-5, err_msg=name)


CONSTRAINT_FIXTURE = textwrap.dedent("""
    import sys
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    big = bpy.data.objects.new("Big", None)  # an Empty at scale 2
    bpy.context.scene.collection.objects.link(big)
    big.scale = (2.0, 2.0, 2.0)
    for k, (name, kind) in enumerate((("Copied", "COPY_SCALE"), ("Adopted", "CHILD_OF"))):
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0)
        obj = bpy.context.object
        obj.name = name
        constraint = obj.constraints.new(kind)
        constraint.target = big
        if kind == "CHILD_OF":
            constraint.inverse_matrix.identity()
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0, location=(6.0, 0.0, 0.0))
    leader = bpy.context.object
    leader.name = "Leader"
    leader.scale = (2.0, 2.0, 2.0)
    follower = bpy.data.objects.new("Follower", None)  # copies the Leader's scale
    bpy.context.scene.collection.objects.link(follower)
    follower.constraints.new("COPY_SCALE").target = leader
    pulser = bpy.data.objects.new("Pulser", None)  # a driven scale, on the parent
    bpy.context.scene.collection.objects.link(pulser)
    pulser.driver_add("scale", 0).driver.expression = "2"
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, radius=1.0, location=(0.0, 6.0, 0.0))
    bpy.context.object.name = "Riding"
    bpy.context.object.parent = pulser
    bpy.context.view_layer.update()
    bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
""")


@needs_bpy
def test_a_scale_from_constraints_is_not_applied_twice(tmp_path):
    make_fixture(CONSTRAINT_FIXTURE, tmp_path / "held.blend")
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "held.blend", "--out", out, "--format", "blend", "--values", "npy", "-q",
                     "--step", "curvature:mean")
    assert proc.returncode == 0, proc.stderr
    tail = "so it is not applied to the mesh: its values describe the mesh at scale 1, its outputs are at its world scale"
    head = f"lapis_batch: warning: {tmp_path / 'held.blend'}: "
    assert sorted(proc.stderr.strip().splitlines()) == [
        head + f"'Adopted': it has constraints ('Child Of'), which can set its scale, {tail}",
        head + f"'Copied': it has constraints ('Copy Scale'), which can set its scale, {tail}",
        head + f"'Leader': constraint 'Copy Scale' of 'Follower' follows its transform, {tail}",
        head + f"'Riding': the scale of its parent 'Pulser' is animated, {tail}"]
    probe = subprocess.run([sys.executable, "-c", PROBE_WORLD, str(out / "held.blend"), "Copied", "Adopted",
                            "Leader", "Follower"], capture_output=True, text=True, timeout=120)
    rows = {line.split()[0]: [float(x) for x in line.split()[1:]] for line in probe.stdout.splitlines()
            if line.split()[:1] in (["Copied"], ["Adopted"], ["Leader"], ["Follower"])}
    for name, far in (("Copied", 2.0), ("Adopted", 2.0), ("Leader", 8.0)):  # (the farthest vertex: was 4, 10)
        assert rows[name][6] == pytest.approx(far, rel=1e-4), (name, probe.stdout + probe.stderr)
    assert rows["Follower"][3:6] == pytest.approx([2, 2, 2], rel=1e-5), probe.stdout + probe.stderr
    for name in ("Copied", "Adopted", "Leader"):  # as warned: world positions, values of the unscaled mesh
        positions = np.load(out / f"held.{name}.positions.npy") - (np.array([6.0, 0, 0]) if name == "Leader" else 0)
        np.testing.assert_allclose(np.linalg.norm(positions, axis=1).max(), 2.0, rtol=1e-4, err_msg=name)
        assert np.median(np.load(out / f"held.{name}.mean_curvature.npy")) == pytest.approx(1.0, rel=0.05)


SLOTTED_FIXTURE = textwrap.dedent("""
    import sys
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not hasattr(bpy.types, "ActionSlot"):
        raise SystemExit(3)  # (Blender before 4.4: no slotted actions)
    action = bpy.data.actions.new("Shared")
    slots = {name: action.slots.new(id_type="OBJECT", name=name) for name in ("Moves", "Grows")}
    strip = action.layers.new("Layer").strips.new(type="KEYFRAME")
    for name, path, end in (("Moves", "location", 1.0), ("Grows", "scale", 3.0)):
        curve = strip.channelbags.new(slots[name]).fcurves.new(path, index=0)
        curve.keyframe_points.insert(1, 1.0 if path == "scale" else 0.0)
        curve.keyframe_points.insert(10, end)
    # A: the action's Moves slot (its Grows slot scales another object); B: the same through an NLA
    # strip; C: an NLA strip of the Grows slot (its scale is animated: left as it is).
    for k, (name, slot, nla) in enumerate((("A", "Moves", False), ("B", "Moves", True), ("C", "Grows", True))):
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=1.0, location=(4.0 * k, 0.0, 0.0))
        obj = bpy.context.object
        obj.name = name
        obj.scale = (2.0, 2.0, 2.0)
        data = obj.animation_data_create()
        if nla:
            nla_strip = data.nla_tracks.new().strips.new("Shared", 1, action)
            nla_strip.action_slot = slots[slot]
        else:
            data.action = action
            data.action_slot = slots[slot]
    grower = bpy.data.objects.new("Grower", None)
    bpy.context.scene.collection.objects.link(grower)
    grower.animation_data_create().action = action
    grower.animation_data.action_slot = slots["Grows"]
    bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
""")


@needs_bpy
def test_another_objects_slot_of_a_shared_action_does_not_animate_this_ones_scale(tmp_path):
    made = subprocess.run([sys.executable, "-c", SLOTTED_FIXTURE, str(tmp_path / "slots.blend")],
                          capture_output=True, text=True, timeout=120)
    if made.returncode == 3:
        pytest.skip("no slotted actions before Blender 4.4 (the non-slotted path: the animated-scale test)")
    assert made.returncode == 0, made.stderr
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "slots.blend", "--out", out, "--format", "blend", "-q", "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"lapis_batch: warning: {tmp_path / 'slots.blend'}: 'C': its scale is animated, so it is not "
        "applied to the mesh: its values describe the mesh at scale 1, its outputs are at its world scale"]
    probe = subprocess.run([sys.executable, "-c", PROBE_WORLD, str(out / "slots.blend"), "A", "B", "C"],
                           capture_output=True, text=True, timeout=120)
    rows = {line.split()[0]: [float(x) for x in line.split()[1:]] for line in probe.stdout.splitlines()
            if line.split()[:1] in (["A"], ["B"], ["C"])}
    assert rows["A"][3:] == pytest.approx([1, 1, 1, 2.0], rel=1e-5), probe.stdout + probe.stderr
    assert rows["B"][3:] == pytest.approx([1, 1, 1, 2.0], rel=1e-5), probe.stdout + probe.stderr
    assert rows["C"][3:6] == pytest.approx([1, 2, 2], rel=1e-5), probe.stdout + probe.stderr  # (frame 1: x 1)


# --------------------------------------------------------------------------- warnings on stderr

@needs_bpy
@pytest.mark.parametrize("options", [["-q"], ["-q", "--jobs", "2"], []])
def test_operator_warnings_go_to_stderr_also_with_quiet(tmp_path, inputs, options):
    out = tmp_path / "out"
    proc = run_batch(inputs / "displaced.blend", inputs / "ball.obj", "--out", out, *options, "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"lapis_batch: warning: {inputs / 'displaced.blend'}: 'Icosphere' has modifiers: Lapis used the mesh "
        "without them (use_evaluated=True uses them)"]
    assert "has modifiers" not in proc.stdout
    assert sorted(os.listdir(out)) == ["ball.ply", "displaced.ply"]


@needs_bpy
def test_an_empty_mesh_object_in_a_blend_is_skipped_with_a_warning(tmp_path):
    make = textwrap.dedent("""
        import sys
        import bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
        bpy.context.object.name = "Ball"
        bpy.context.scene.collection.objects.link(bpy.data.objects.new("EmptyMesh", bpy.data.meshes.new("Nothing")))
        bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1] + "/some_empty.blend")
        bpy.data.objects.remove(bpy.data.objects["Ball"])
        bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1] + "/all_empty.blend")
    """)
    make_fixture(make, tmp_path)
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "some_empty.blend", "--out", out, "-q", "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"lapis_batch: warning: {tmp_path / 'some_empty.blend'}: skipped 1 empty mesh object (no vertices): "
        "'EmptyMesh'"]
    assert os.listdir(out) == ["some_empty.ply"] and "mean_curvature" in read_ply(out / "some_empty.ply").dtype.names
    proc = run_batch(tmp_path / "all_empty.blend", "--out", tmp_path / "out2", "--step", "curvature")
    assert_failed(proc, EXIT_FAILED, "all_empty.blend: the mesh is empty (no vertices)")


@pytest.mark.parametrize("text, fragment", [
    ("curvature:range_mode=manual,range_min=2,range_max=1", "curvature: range_min=2 is above range_max=1"),
    ("principal:range_min=0.5,range_max=-0.5", "principal: range_min=0.5 is above range_max=-0.5"),
    # One end given: the other is the operator's default (0 to 1), not "anything goes" (a KeyError).
    ("curvature,range_mode=manual,range_max=-1", "curvature: range_min=0 (the default) is above range_max=-1"),
    ("curvature:range_min=5", "curvature: range_min=5 is above range_max=1 (the default)"),
    ("curvature:gaussian,signed=1", "curvature: signed=1 is for kind=mean only"),
    ("curvature:uniform,signed=1", "not kind=uniform_mean"),
])
def test_a_reversed_range_and_signed_for_another_kind_are_usage_errors(text, fragment):
    with pytest.raises(BatchError) as error:
        parse_args(["a.obj", "--step", text])
    assert error.value.code == EXIT_USAGE and fragment in str(error.value)
    parse_step("curvature:range_min=1,range_max=1")  # (a range of one value is the user's to ask for)
    parse_step("curvature:range_min=0.5")
    parse_step("curvature:range_max=0")
    parse_step("curvature:mean,signed=1")


@needs_bpy
def test_one_end_of_a_range_is_checked_against_the_operators_own_default(monkeypatch):
    import bpy
    from _lapis import ensure_lapis

    ensure_lapis()
    assert {key: lapisbatch.steps.operator_properties(bpy, "lapis_curvature")[key].default
            for key in ("range_min", "range_max")} == lapisbatch.steps.RANGE_DEFAULTS
    # (as if the operator's default were not the table's: the RNA has the last word)
    monkeypatch.setitem(lapisbatch.steps.RANGE_DEFAULTS, "range_max", 100.0)
    step = parse_step("curvature:range_min=5")
    with pytest.raises(BatchError, match=r"curvature: range_min=5 is above range_max=1 \(the default\)") as error:
        resolve_steps([step], bpy)
    assert error.value.code == EXIT_USAGE


@needs_bpy
def test_sigterm_during_an_operator_prints_one_line_and_no_traceback(tmp_path, inputs):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, SCRIPT, inputs / "ball.obj", "--out", out,
                             "--step", "smooth:cotan,iterations=100000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = ""
    while "read in" not in line:  # "lapis: ...: 1 mesh object, ... read in": the operator runs next
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
    time.sleep(1.5)  # (100,000 iterations take longer than this anywhere)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + 15, (stdout, stderr)
    assert stderr.strip().splitlines() == ["lapis_batch: terminated (nothing of the unfinished work was written)"]
    assert "Traceback" not in stdout and "KeyboardInterrupt" not in stdout, stdout
    assert no_files(out)


@needs_bpy
def test_jobs_progress_lines_name_their_input(tmp_path, inputs):
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--jobs", "2", "--out", tmp_path / "out",
                     "--step", "smooth", "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    names = (f"{inputs / 'ball.obj'}: ", f"{inputs / 'torus.ply'}: ")
    steps = [line for line in proc.stdout.splitlines() if "[1/2] smooth" in line or "[2/2] curvature" in line
             or "  wrote " in line or line.startswith(tuple(n + "Info: " for n in names))]
    assert len(steps) >= 6, proc.stdout
    for name in names:
        assert sum(line.startswith(name + "[") for line in steps) == 2, proc.stdout
        assert f"{name}lapis: {name}" not in proc.stdout  # (named once)
        assert any(line.startswith(name + "1 mesh object, ") for line in proc.stdout.splitlines()), proc.stdout
    assert all(line.startswith(names) for line in steps), proc.stdout


def test_progress_of_a_long_call_is_passed_on_while_it_runs_and_the_rest_at_its_end(capfd):
    """Blender's output is collected around each call, to sort its warnings onto stderr; the
    add-on's progress lines of a step that runs for minutes must not wait for its end."""
    capfd.readouterr()
    seen = ""
    with lapisbatch.blender_output._blender_output("scan.ply"):
        # (to the file descriptors, as Blender's C code and the operators' reports write)
        os.write(1, b"Lapis cotan smoothing (iterations): 170 of 200 done, 12.3 s\n")
        os.write(1, b"Warning: 'Scan' has 2 bow-tie vertices\n")
        os.write(2, b"Info: Smoothed 5 vertices\n")
        deadline = time.monotonic() + 10.0
        while "170 of 200" not in seen and time.monotonic() < deadline:
            time.sleep(0.05)
            seen += capfd.readouterr().out
        assert "Lapis cotan smoothing (iterations): 170 of 200 done, 12.3 s" in seen  # while the call runs
        assert "bow-tie" not in seen and "Smoothed" not in seen  # (sorted at its end)
    out, err = capfd.readouterr()
    assert "lapis_batch: warning: scan.ply: 'Scan' has 2 bow-tie vertices" in err
    assert "Info: Smoothed 5 vertices" in out


def fresh_batch_module():
    """The batch tool's Blender output handling loaded anew, with the modules whose state it reads
    (report, signals), so that their module-level state is fresh; the suite's own copies stay in
    sys.modules for the other tests."""
    ours = {name: module for name, module in sys.modules.items() if name == "lapisbatch" or name.startswith("lapisbatch.")}
    for name in ours:
        del sys.modules[name]
    try:
        return importlib.import_module("lapisbatch.blender_output")
    finally:
        for name in [name for name in sys.modules if name == "lapisbatch" or name.startswith("lapisbatch.")]:
            del sys.modules[name]
        sys.modules.update(ours)


def test_blender_log_warnings_are_warnings_and_a_failed_calls_error_is_left_out(capfd):
    fresh = fresh_batch_module()
    capfd.readouterr()
    with fresh._blender_output("bad.obj"):
        for k in range(3):  # (Blender 5's log; one line per dropped face)
            os.write(2, f"00:00.492  io.obj           | WARNING Invalid vertex index {99999 + k} (valid range "
                        "[0, 4)), ignoring face\n".encode())
        os.write(2, b"Invalid vertex index 7 (valid range [0, 4)), ignoring face\n")  # (Blender 4.2's)
        os.write(1, b"00:00.500  blend            | Read blend: x\n")
    out, err = capfd.readouterr()
    assert err.splitlines() == [
        "lapis_batch: warning: bad.obj: io.obj: Invalid vertex index 99999 (valid range [0, 4)), ignoring face "
        "(and 3 more like it)"]
    assert out.count("ignoring face") == 3 and "Read blend: x" in out  # (the rest: progress)
    with pytest.raises(RuntimeError):
        with fresh._blender_output("bad.obj"):
            os.write(1, b"Error: 'B' has no faces\n")
            raise RuntimeError("Error: 'B' has no faces")
    out, err = capfd.readouterr()
    assert "has no faces" not in out + err  # (the script's own one-line error says it)


def test_many_warnings_of_one_kind_are_capped_and_control_characters_shown_as_marks(capfd):
    """A binary file named .obj: one warning per "line" of it (11,000), raw bytes (ESC) and all."""
    fresh = fresh_batch_module()
    capfd.readouterr()
    with fresh._blender_output("scan.obj"):
        for k in range(30):
            junk = bytes([0x1B, ord("["), ord("A") + k % 26, 7, ord("a") + k % 26, 0x9B & 0x7F, ord("z")] * (k + 1))
            os.write(2, b"00:00.492  io.obj           | WARNING OBJ element not recognized: '" + junk + b"'\n")
    out, err = capfd.readouterr()
    lines = err.splitlines()
    assert len(lines) == 21, err
    assert all(line.startswith("lapis_batch: warning: scan.obj: io.obj: OBJ element not recognized: '?[")
               for line in lines[:20]), lines[0]
    assert lines[20] == "lapis_batch: warning: scan.obj: io.obj: OBJ element not recognized: 10 more warnings " \
        "of this kind left out"
    assert not any(ord(c) < 32 for c in err.replace("\n", ""))



def test_warnings_that_start_with_a_number_are_capped_by_their_own_kind(capfd):
    """The kind ended at the first digit: every warning that starts with a number was of one kind
    ("io.ply: "), so 20 of one such warning left none of another. The kind masks the numbers."""
    fresh = fresh_batch_module()
    capfd.readouterr()
    with fresh._blender_output("scan.ply"):
        for k in range(25):
            os.write(2, f"00:00.492  io.ply           | WARNING {k + 2} faces dropped: 'f{chr(97 + k)}'\n".encode())
        for k in range(3):
            os.write(2, f"00:00.492  io.ply           | WARNING {k + 2} vertices merged: 'v{chr(97 + k)}'\n".encode())
        for k in range(22):  # (one kind whatever the index: only the quoted part differs more)
            os.write(2, f"00:00.492  io.ply           | WARNING Invalid vertex index {k}: 'i{chr(97 + k)}'\n".encode())
    _, err = capfd.readouterr()
    lines = [line[len("lapis_batch: warning: scan.ply: io.ply: "):] for line in err.splitlines()]
    passed = [line for line in lines if "left out" not in line]
    assert len([line for line in passed if "faces dropped: '" in line]) == 20, err
    assert len([line for line in passed if "vertices merged: '" in line]) == 3, err
    assert len([line for line in passed if line.startswith("Invalid vertex index ")]) == 20, err
    assert len(passed) == 43 and [line for line in lines if "left out" in line] == [
        "# faces dropped: 5 more warnings of this kind left out",
        "Invalid vertex index #: 2 more warnings of this kind left out"], err

@needs_bpy
def test_an_importer_that_drops_faces_says_so_on_stderr(tmp_path):
    V, F = sphere()
    write_obj(tmp_path / "bad.obj", V, F)
    with open(tmp_path / "bad.obj", "a") as f:
        f.writelines(f"f 1 2 {len(V) + 10 + k}\n" for k in range(50))
    proc = run_batch(tmp_path / "bad.obj", "--out", tmp_path / "out", "-q", "--step", "curvature")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"lapis_batch: warning: {tmp_path / 'bad.obj'}: io.obj: "
                                                   f"Invalid vertex index {len(V) + 9} "), proc.stderr
    assert lines[0].endswith("ignoring face (and 49 more like it)"), proc.stderr


@needs_bpy
@pytest.mark.parametrize("mode", [[], ["-k"], ["-j", "2"]], ids=["all-or-nothing", "keep-going", "jobs"])
def test_report_says_in_json_what_the_run_did(inputs, tmp_path, mode):
    """A pipeline reads --report instead of parsing the progress lines: the exit code, the files
    written, each input's status and error, and every warning and error line."""
    import json

    out, report = tmp_path / "out", tmp_path / "logs" / "run.json"  # (its folder is made)
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--out", out, "--step", "curvature",
                     "--step", "smooth:implicit,iterations=1,preserve_volume=1", "--report", report, "-q", *mode)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(report.read_text())
    assert data["exit_code"] == 0 and data["errors"] == []
    assert data["written"] == sorted(str(out / name) for name in ("ball.ply", "torus.ply"))
    assert [(r["input"], r["status"]) for r in data["inputs"]] == [(str(inputs / "ball.obj"), "ok"),
                                                                  (str(inputs / "torus.ply"), "ok")]
    assert all(r["vertices"] > 0 and r["seconds"] >= 0 for r in data["inputs"])
    assert data["warnings"] == [line for line in proc.stderr.splitlines() if "warning" in line]
    # A failing input: all or nothing writes nothing, and says which input failed and why.
    proc = run_batch(inputs / "ball.obj", inputs / "garbage.ply", "--out", tmp_path / "out2", "--report", report,
                     "-q", *mode)
    assert proc.returncode == EXIT_FAILED
    data = json.loads(report.read_text())
    assert data["exit_code"] == EXIT_FAILED
    statuses = {os.path.basename(r["input"]): r["status"] for r in data["inputs"]}
    assert statuses["garbage.ply"] == "FAILED"
    assert statuses["ball.obj"] == ("withheld" if not mode else "ok")
    assert data["written"] == ([] if not mode else [str(tmp_path / "out2" / "ball.ply")])
    assert data["errors"] and all(line in proc.stderr for line in data["errors"])
    assert any("garbage.ply" in line for line in data["errors"])


def test_report_must_be_json_and_a_usage_error_is_reported_too(inputs, tmp_path):
    import json

    before = (inputs / "ball.obj").read_bytes()
    for report in (inputs / "ball.obj", tmp_path / "out" / "ball.ply", tmp_path):  # an input, an output, a folder
        proc = run_batch(inputs / "ball.obj", "--out", tmp_path / "out", "--report", report, "-q")
        assert_failed(proc, EXIT_USAGE, "--report")
    assert (inputs / "ball.obj").read_bytes() == before and not (tmp_path / "out").exists()
    assert not [name for name in os.listdir(tmp_path) if "lapis-tmp" in name]
    # A usage error the parse finds: the report says so (an earlier run's report would say success).
    report = tmp_path / "run.json"
    report.write_text('{"exit_code": 0}')
    proc = run_batch(inputs / "ball.obj", "--out", tmp_path / "out", "--report", report, "-q",
                     "--step", "save:x", "--step", "save:x")
    assert_failed(proc, EXIT_USAGE, "save label 'x' used twice")
    data = json.loads(report.read_text())
    assert data["exit_code"] == EXIT_USAGE and data["written"] == []
    assert data["errors"] == [proc.stderr.strip()]


@needs_bpy
@pytest.mark.parametrize("mode", [["-k"], ["-j", "2"]], ids=["keep-going", "jobs"])
def test_report_of_a_run_stopped_halfway_lists_what_it_wrote(inputs, tmp_path, mode):
    import json

    # The SIGTERM hits the process working on the torus: the run itself with -k (exit 143), the
    # torus' worker with --jobs (that input fails, the run goes on: exit 1).
    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", "--out", out, "--report", report, "-q", *mode,
                     env={"LAPIS_BATCH_TEST_CRASH": "torus.", "LAPIS_BATCH_TEST_SIGNAL": "TERM"})
    expected = 128 + 15 if mode == ["-k"] else EXIT_FAILED
    assert proc.returncode == expected, (proc.stdout, proc.stderr)
    data = json.loads(report.read_text())
    assert data["exit_code"] == expected
    assert data["written"] == sorted(str(p) for p in out.iterdir()) == [str(out / "ball.ply")]
    statuses = {os.path.basename(r["input"]): r["status"] for r in data["inputs"]}
    assert statuses == {"ball.obj": "ok", "torus.ply": "interrupted" if mode == ["-k"] else "FAILED"}


@needs_bpy
@pytest.mark.parametrize("mode", [[], ["-k"]], ids=["all-or-nothing", "keep-going"])
def test_report_of_an_interrupted_run_lists_every_input(inputs, tmp_path, mode):
    import json

    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = run_batch(inputs / "ball.obj", inputs / "torus.ply", inputs / "noisy.ply", "--out", out, "--report", report,
                     "-q", *mode, env={"LAPIS_BATCH_TEST_CRASH": "torus.", "LAPIS_BATCH_TEST_SIGNAL": "TERM"})
    assert proc.returncode == 128 + 15, (proc.stdout, proc.stderr)
    data = json.loads(report.read_text())
    assert data["status"] == "finished" and data["exit_code"] == 128 + 15
    assert [(os.path.basename(r["input"]), r["status"]) for r in data["inputs"]] == [
        ("ball.obj", "ok" if mode else "withheld"), ("torus.ply", "interrupted"), ("noisy.ply", "not run")]


@needs_bpy
def test_a_killed_run_leaves_a_running_report_not_the_last_runs(inputs, tmp_path):
    import json

    out, report = tmp_path / "out", tmp_path / "run.json"
    proc = run_batch(inputs / "ball.obj", "--out", out, "--report", report, "-q")
    assert proc.returncode == 0 and json.loads(report.read_text())["exit_code"] == 0
    proc = subprocess.Popen([sys.executable, SCRIPT, inputs / "ball.obj", inputs / "torus.ply", "--out", out,
                             "--report", report, "--step", "smooth:cotan,iterations=100000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = ""
    while "read in" not in line:  # (it works on the ball now)
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
    proc.kill()  # (SIGKILL: the OOM killer, a lost node)
    proc.communicate(timeout=60)
    data = json.loads(report.read_text())
    assert data["status"] == "running" and data["exit_code"] is None and data["written"] == []
    assert [(r["input"], r["status"]) for r in data["inputs"]] == [(str(inputs / "ball.obj"), "not run"),
                                                                  (str(inputs / "torus.ply"), "not run")]


TRACKED_FIXTURE = textwrap.dedent("""
    import sys
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0)
    ball = bpy.context.object
    ball.name = "Ball"
    ball.scale = (2.0, 2.0, 2.0)
    ball.constraints.new("COPY_LOCATION").mute = True  # a muted constraint acts on nothing
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(camera)
    camera.location = (0.0, -10.0, 0.0)
    camera.constraints.new("TRACK_TO").target = ball  # reads the ball's place, not its scale
    bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
""")


@needs_bpy
def test_constraints_that_cannot_touch_a_scale_leave_it_applied(tmp_path):
    make_fixture(TRACKED_FIXTURE, tmp_path / "tracked.blend")
    out = tmp_path / "out"
    proc = run_batch(tmp_path / "tracked.blend", "--out", out, "--values", "npy", "-q", "--step", "curvature:mean")
    assert proc.returncode == 0, proc.stderr
    assert "scale" not in proc.stderr
    positions = np.load(out / "tracked.positions.npy")
    H = np.load(out / "tracked.mean_curvature.npy")
    radius = np.linalg.norm(positions - positions.mean(axis=0), axis=1)
    assert np.median(radius) == pytest.approx(2.0, rel=0.02)
    assert np.median(H) == pytest.approx(0.5, rel=0.05)  # values of the sphere written: radius 2


def test_progress_and_warning_lines_are_written_whole(monkeypatch):
    """A line and its newline go out in one write: print writes them apart, and with
    PYTHONUNBUFFERED (write-through streams, as CI has) --jobs workers sharing stdout ran two
    lines together ('... 0.7578/tmp/torus.ply: [1/2] smooth ...', then both newlines)."""
    writes = {"stdout": [], "stderr": []}

    class Recorder:
        def __init__(self, name):
            self.name = name

        def write(self, text):
            writes[self.name].append(text)
            return len(text)

        def flush(self):
            pass

    monkeypatch.setattr(sys, "stdout", Recorder("stdout"))
    monkeypatch.setattr(sys, "stderr", Recorder("stderr"))
    monkeypatch.setattr(lapisbatch.report, "_line_prefix", "in/ball.obj: ")
    monkeypatch.setattr(lapisbatch.report, "_report", None)
    lapisbatch.report._echo("[1/2] smooth method=UNIFORM: 0.01 s")
    lapisbatch.report._stderr_line("lapis_batch: warning: in/ball.obj: 3 bow-tie vertices")
    assert writes == {"stdout": ["in/ball.obj: [1/2] smooth method=UNIFORM: 0.01 s\n"],
                      "stderr": ["lapis_batch: warning: in/ball.obj: 3 bow-tie vertices\n"]}

"""scripts/lapis_batch.py: step syntax, the pipeline, every error path, one end-to-end run per input format.

Parsing runs in-process (the script imports bpy only in ``run``). Everything that needs
Blender runs the script in a subprocess with this same interpreter (``sys.executable``),
so the file tests whichever bpy the suite runs under; it skips cleanly without bpy.
"""

import importlib.util
import os
import struct
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(REPO_ROOT, "scripts", "lapis_batch.py")
sys.path.insert(0, os.path.join(REPO_ROOT, "scripts"))

import lapis_batch  # noqa: E402
from lapis_batch import EXIT_FAILED, EXIT_USAGE, BatchError, parse_args, parse_step  # noqa: E402

HAVE_BPY = importlib.util.find_spec("bpy") is not None
needs_bpy = pytest.mark.skipif(not HAVE_BPY, reason="bpy is not installed")


# --------------------------------------------------------------------------- helpers

def run_batch(*args, cwd=None):
    proc = subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)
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
""")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Small inputs in every format, and broken ones, in one folder."""
    folder = tmp_path_factory.mktemp("inputs")
    V, F = sphere()
    write_obj(folder / "ball.obj", V, F)
    write_ply_ascii(folder / "ball.ply", V, F)
    write_stl(folder / "ball.stl", V, F)
    (folder / "loose.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\n")
    (folder / "nothing.obj").write_text("# no geometry\n")
    (folder / "garbage.ply").write_bytes(b"not a ply file\n" + bytes(range(256)))
    (folder / "zero.stl").write_bytes(b"\0" * 80 + struct.pack("<I", 0))
    (folder / "mesh.xyz").write_text("1 2 3\n")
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
    ("save:smoothed", "save", {"label": "smoothed"}),
    ("reload", "reload", {}),
])
def test_parse_step(text, name, params):
    step = parse_step(text)
    assert (step.name, step.params) == (name, params)
    assert type(step.params.get("iterations", 0)) is int


@pytest.mark.parametrize("text, fragment", [
    ("sharpen", "unknown step 'sharpen'"),
    ("smooth:uniform,iters=3", "unknown parameter 'iters'"),
    ("smooth:iterations=-1", "iterations='-1' should be"),
    ("smooth:iterations=2.5", "should be an integer"),
    ("smooth:step=1.5", "step='1.5' should be a number from 0.0 to 1.0"),
    ("smooth:bilateral", "method='bilateral' should be one of uniform, cotan"),
    ("curvature:kind=principal", "kind='principal'"),
    ("curvature:signed=maybe", "should be 0 or 1"),
    ("curvature:percentile=nan", "percentile"),
    ("enhance:alpha=3,alpha=4", "given twice"),
    ("save", "save needs a label"),
    ("save:a/b", "letters, digits"),
    ("reload:now", "unknown parameter"),
])
def test_parse_step_errors(text, fragment):
    with pytest.raises(ValueError, match=None) as error:
        parse_step(text)
    assert fragment in str(error.value)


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
    (["a/m.obj", "b/m.ply"], "would both write 'm.*'"),
])
def test_parse_args_errors(argv, fragment):
    with pytest.raises(BatchError) as error:
        parse_args(argv)
    assert error.value.code == EXIT_USAGE
    assert fragment in str(error.value)


def test_main_usage_error_in_process(capsys, tmp_path):
    assert lapis_batch.main(["x.obj", "--step", "blur", "--out", str(tmp_path / "o")]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lapis_batch: error: --step: unknown step 'blur'")
    assert no_files(tmp_path / "o")


def test_help_documents_steps_examples_and_exit_codes(capsys):
    assert lapis_batch.main(["--help"]) == 0
    text = capsys.readouterr().out
    for fragment in ("curvature[:KIND]", "smooth[:METHOD]", "enhance[:METHOD]", "save:LABEL", "reload",
                     "exit codes:", "examples:", "--step enhance --step smooth:uniform,iterations=3 --step enhance",
                     "blender --background --python scripts/lapis_batch.py --"):
        assert fragment in text


@needs_bpy
def test_steps_match_the_operators():
    """The script's parameter table is the operators' own properties, enum items and ranges."""
    import bpy
    from _lapis import ensure_lapis

    ensure_lapis()
    for name, (operator, _, spec) in lapis_batch.STEPS.items():
        if operator is None:
            continue
        props = {p.identifier: p for p in getattr(bpy.ops.mesh, operator).get_rna_type().properties
                 if p.identifier != "rna_type"}
        assert set(spec) <= set(props), name  # every script parameter is an operator property
        unexposed = sorted(set(props) - set(spec))
        if unexposed:  # new operator options: the batch script should learn them
            warnings.warn(f"lapis_batch step '{name}' does not expose {', '.join(unexposed)}")
        for key, convert in spec.items():
            prop = props[key]
            if prop.type == "ENUM":
                assert set(convert.choices.values()) == {item.identifier for item in prop.enum_items}
            if prop.type in ("INT", "FLOAT") and prop.hard_max < 1e30:
                convert(str(prop.hard_min)), convert(str(prop.hard_max))
                for outside in (prop.hard_min - 1, prop.hard_max + 1):
                    with pytest.raises(ValueError):
                        convert(str(outside))
    assert set(lapis_batch.CURVATURE_ATTRIBUTES.values()) == {
        "mean_curvature_uniform", "mean_curvature", "gaussian_curvature"}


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
    assert_failed(run_batch(inputs, "--out", out), EXIT_FAILED, "not a file")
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
     "step 2 (curvature kind=GAUSSIAN area=BARYCENTRIC) failed: 'Icosphere' has 1 vertices with NaN"),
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

"""Lapis against its peers on a torus of 10k, 100k and 1M vertices: side by side, numerically checked.

    bash scripts/benchmark.sh                       # creates .venv/bench-5.3 once, then every size
    bash scripts/benchmark.sh --sizes 1M --repeat 4 --rounds 2  # the implementations in turn
    python scripts/benchmark.py --quick             # a few seconds: a tiny torus (the CI smoke run)

Every implementation runs in its own worker process (this script with ``--worker NAME``) on the
same float32-rounded torus (Blender stores float32 positions, so every tool starts from the same
numbers). A worker times each operation ``--repeat`` times, and measures the peak resident memory
above what the process held just before the call (Linux ``/proc/self/clear_refs`` resets the
high-water mark). ``--rounds N`` runs every worker N times, in turn, so that every implementation
meets the machine's slow and fast spells alike; a row shows the best and the median of all its
runs. Results are written to a temporary folder and compared here, where the definitions match,
so a fast wrong answer cannot pass: the script exits 1 when a check that should agree does not.

Lapis is timed three ways: through its Blender operators on a Blender mesh (reading and writing
the mesh included; "cold" = its connectivity cache cleared first, "cached" = a repeated call on
known connectivity, positions not seen before),
and its numpy core from arrays (topology built inside the timing). Peers that are not installed
are skipped with a message (``pip install -r requirements/benchmark.txt``).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

SCRIPTS = os.path.dirname(os.path.abspath(__file__))
REPO_ROOT = os.path.dirname(SCRIPTS)
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

ITERATIONS = 10  # smoothing iterations of every smoothing row, as in the targets
WORKERS = ("lapis", "libigl", "pymeshlab", "open3d", "trimesh")
INSTALL_HINT = "pip install -r requirements/benchmark.txt (or run scripts/benchmark.sh)"

# Operations (rows) and the targets of issue 5: Lapis operator time <= ratio x the peer's time.
OPERATIONS = {
    "curvature": "mean + Gaussian curvature",
    "uniform": f"uniform smoothing x{ITERATIONS}",
    "cotan": f"Laplace-Beltrami smoothing x{ITERATIONS}",
    "enhance": f"enhancement (cotan x{ITERATIONS}, alpha 2)",
    "uniform_mean": "uniform mean curvature",
}
TARGETS = {
    "curvature": ("libigl", 0.5),
    "uniform": ("open3d_simple", 1.0),
    "cotan": ("meshlab", 0.5),
}
LINEARITY_LIMIT = 12.0
MEMORY_LIMIT_MB = 1536.0


# -- the mesh ---------------------------------------------------------------------------------


def parse_size(text):
    """'10k' -> 10000, '1M' -> 1000000, '2500' -> 2500."""
    text = text.strip().lower()
    scale = {"k": 1_000, "m": 1_000_000}.get(text[-1:], 1)
    return int(float(text[:-1] if scale != 1 else text) * scale)


def torus_grid(n_vertices):
    """Segments ``(major, minor)`` of a torus with about ``n_vertices`` vertices (R/r = 4)."""
    minor = max(3, round((n_vertices / 4.0) ** 0.5))
    major = max(3, round(n_vertices / minor))
    return major, minor


def make_torus(n_vertices):
    """``(V (n,3) float64 rounded to float32, F (m,3) int64)``: the benchmark mesh."""
    from addon.core.primitives import torus

    V, F = torus(*torus_grid(n_vertices))
    return V.astype(np.float32).astype(np.float64), F


# -- measuring ----------------------------------------------------------------------------------


def _status_mb(field):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _reset_peak():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def warm_memory(megabytes):
    """Touch (and free) memory once, so no timing pays this VM's first-touch cost of fresh pages."""
    if megabytes > 0:
        blocks = [np.ones(16 * 1024 * 1024 // 8) for _ in range(int(megabytes) // 16)]
        del blocks
        gc.collect()


def measure(fn, repeat, before=None, warmup=0):
    """The wall times of ``repeat`` calls of ``fn()``, the peak memory (MB) above the process's
    memory just before a call, and the first timed call's result. ``before()`` runs untimed before
    each; ``warmup`` more calls run first, untimed but counted in the peak (a first call in a fresh
    process is the one that needs memory the process does not hold yet)."""
    times, peak, result = [], None, None
    for r in range(warmup + repeat):
        if before is not None:
            before()
        gc.collect()
        can_reset = _reset_peak()
        base = _status_mb("VmRSS")
        start = time.perf_counter()
        out = fn()
        elapsed = time.perf_counter() - start
        top = _status_mb("VmHWM")
        if can_reset and base is not None and top is not None:
            peak = max(peak or 0.0, top - base)
        if r >= warmup:
            times.append(elapsed)
            if r == warmup:
                result = out
        del out
    return times, peak, result


class Recorder:
    """Rows and arrays of one worker, saved for the orchestrator."""

    def __init__(self, name, outdir, warmup=0):
        self.name, self.outdir, self.warmup = name, outdir, warmup
        self.rows, self.arrays, self.notes = [], {}, []

    def time(self, op, impl, fn, repeat, before=None, keep=None):
        times, peak, result = measure(fn, repeat, before, self.warmup)
        self.rows.append({"op": op, "impl": impl, "times": times, "peak_mb": peak})
        print(f"  [{self.name}] {OPERATIONS[op]:<36} {impl:<34} {min(times):8.3f} s", flush=True)
        if keep is not None and result is not None:
            for key, value in keep(result).items():
                self.arrays[key] = np.asarray(value)
        return result

    def save(self, skipped=None):
        np.savez(os.path.join(self.outdir, f"{self.name}.npz"), **self.arrays)
        with open(os.path.join(self.outdir, f"{self.name}.json"), "w") as f:
            json.dump({"rows": self.rows, "skipped": skipped, "notes": self.notes}, f)


# -- workers ------------------------------------------------------------------------------------


def worker_lapis(V, F, repeat, rec):
    """Lapis through its Blender operators and its numpy core; Blender's own smoothing."""
    import importlib

    from addon.core import MeshTopology

    curvature = importlib.import_module("addon.core.curvature")
    smoothing = importlib.import_module("addon.core.smoothing")
    enhancement = importlib.import_module("addon.core.enhancement")
    n = len(V)

    # The numpy core, from arrays; the topology is built inside each timing.
    def core_curvature():
        topo = MeshTopology.from_triangles(n, F)
        return curvature.mean_curvature(V, topo)[0], curvature.gaussian_curvature(V, topo)[0]

    rec.time("curvature", "lapis_core", core_curvature, repeat,
             keep=lambda r: {"curvature/lapis_core/H": r[0], "curvature/lapis_core/K": r[1]})
    rec.time("uniform_mean", "lapis_core",
             lambda: curvature.uniform_mean_curvature(V, MeshTopology.from_triangles(n, F))[0], repeat)
    rec.time("uniform", "lapis_core",
             lambda: smoothing.smooth_uniform(V, MeshTopology.from_triangles(n, F), ITERATIONS), repeat,
             keep=lambda r: {"uniform/lapis_core/X": r})
    rec.time("cotan", "lapis_core",
             lambda: smoothing.smooth_cotan(V, MeshTopology.from_triangles(n, F), ITERATIONS), repeat,
             keep=lambda r: {"cotan/lapis_core/X": r})
    rec.time("enhance", "lapis_core",
             lambda: enhancement.enhance(V, MeshTopology.from_triangles(n, F), "COTAN", ITERATIONS, 2.0),
             repeat, keep=lambda r: {"enhance/lapis_core/X": r})

    # Untimed references in the peers' own definitions (see the checks in main()).
    topo = MeshTopology.from_triangles(n, F)
    rec.arrays["ref/voronoi/H"] = curvature.mean_curvature(V, topo, area="voronoi")[0]
    rec.arrays["ref/voronoi/K"] = curvature.gaussian_curvature(V, topo, area="voronoi")[0]
    valence = topo.valence.astype(np.float64)
    rec.arrays["ref/simple/X"] = smoothing.smooth_uniform(V, topo, ITERATIONS, step=1.0,
                                                          weights=valence / (valence + 1.0))
    rec.arrays["ref/cotan_full/X"] = smoothing.smooth_cotan(V, topo, ITERATIONS, step=1.0)

    try:
        import bpy
    except ImportError:
        rec.notes.append("Lapis operators and Blender's own smoothing skipped: no bpy in this Python "
                         "(run scripts/benchmark.sh, which uses a venv with bpy)")
        return
    _blender_rows(bpy, V, F, repeat, rec)


def _blender_rows(bpy, V, F, repeat, rec):
    sys.path.insert(0, SCRIPTS)
    from _lapis import ensure_lapis

    bpy.ops.wm.read_factory_settings(use_empty=True)
    ensure_lapis()
    from addon.blender import mesh_io

    n, m = len(V), len(F)
    me = bpy.data.meshes.new("torus")
    me.vertices.add(n)
    me.loops.add(3 * m)
    me.polygons.add(m)
    me.vertices.foreach_set("co", V.astype(np.float32).reshape(-1))
    me.loops.foreach_set("vertex_index", F.astype(np.int32).reshape(-1))
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * m, 3, dtype=np.int32))
    me.polygons.foreach_set("loop_total", np.full(m, 3, dtype=np.int32))
    me.update()
    obj = bpy.data.objects.new("torus", me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    flat32 = V.astype(np.float32).reshape(-1)

    def positions():
        out = np.empty(3 * n, dtype=np.float32)
        me.attributes["position"].data.foreach_get("vector", out)
        return out.reshape(n, 3).astype(np.float64)

    def restore():
        me.attributes["position"].data.foreach_set("vector", flat32)
        me.update()

    def cold():
        restore()
        mesh_io._topology_cache.clear()

    def known_connectivity():
        # A repeated call: the connectivity is cached, but the curvature sums that Lapis keeps
        # for the last positions it saw are dropped, so each run computes its curvature.
        restore()
        for topology in mesh_io._topology_cache.values():
            for key in [k for k in topology.table_names() if isinstance(k, tuple) and k[0] == "curvature_sums"]:
                topology.forget_table(key)

    def point_values(name):
        out = np.empty(n, dtype=np.float32)
        me.attributes[name].data.foreach_get("value", out)
        return out.astype(np.float64)

    def op_curvature():
        bpy.ops.mesh.lapis_curvature(kind="MEAN")
        bpy.ops.mesh.lapis_curvature(kind="GAUSSIAN")
        return point_values("mean_curvature"), point_values("gaussian_curvature")

    keep_hk = lambda impl: lambda r: {f"curvature/{impl}/H": r[0], f"curvature/{impl}/K": r[1]}  # noqa: E731
    rec.time("curvature", "lapis_op", op_curvature, repeat, before=cold, keep=keep_hk("lapis_op"))
    rec.time("curvature", "lapis_op_cached", op_curvature, repeat, before=known_connectivity)
    rec.time("uniform_mean", "lapis_op", lambda: bpy.ops.mesh.lapis_curvature(kind="UNIFORM_MEAN"),
             repeat, before=cold)
    for op, call in (
        ("uniform", lambda: bpy.ops.mesh.lapis_smooth(method="UNIFORM", iterations=ITERATIONS, step=0.5)),
        ("cotan", lambda: bpy.ops.mesh.lapis_smooth(method="COTAN", iterations=ITERATIONS, step=0.5)),
        ("enhance", lambda: bpy.ops.mesh.lapis_enhance(method="COTAN", iterations=ITERATIONS, alpha=2.0)),
    ):
        # Every run starts from the same positions, so the last run's result is the first's.
        rec.time(op, "lapis_op", call, repeat, before=cold, keep=lambda r, op=op: {f"{op}/lapis_op/X": positions()})
        rec.time(op, "lapis_op_cached", call, repeat, before=known_connectivity)

    # Blender's own "Smooth Vertices" (Edit Mode, everything selected), for reference.
    def enter_edit():
        if obj.mode == "EDIT":
            bpy.ops.object.mode_set(mode="OBJECT")
        restore()
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")

    def edit_positions():
        obj.update_from_editmode()
        out = np.empty(3 * n, dtype=np.float32)
        me.vertices.foreach_get("co", out)
        return out.reshape(n, 3).astype(np.float64)

    # Lapis in Edit Mode as well, like Blender's row (the connectivity is known from the rows above).
    for op, method in (("uniform", "UNIFORM"), ("cotan", "COTAN")):
        rec.time(op, "lapis_op_edit",
                 lambda method=method: bpy.ops.mesh.lapis_smooth(method=method, iterations=ITERATIONS, step=0.5),
                 repeat, before=enter_edit, keep=lambda r, op=op: {f"{op}/lapis_op_edit/X": edit_positions()})
    rec.time("uniform", "blender_smooth",
             lambda: bpy.ops.mesh.vertices_smooth(factor=0.5, repeat=ITERATIONS), repeat, before=enter_edit)
    bpy.ops.object.mode_set(mode="OBJECT")
    # The timed runs started from the same positions; rerun once untimed for the check.
    enter_edit()
    bpy.ops.mesh.vertices_smooth(factor=0.5, repeat=ITERATIONS)
    bpy.ops.object.mode_set(mode="OBJECT")
    rec.arrays["uniform/blender_smooth/X"] = positions()
    held = sum(topology.held_bytes() for topology in mesh_io._topology_cache.values())
    rec.notes.append(f"connectivity Lapis keeps between calls on this mesh: {held / 1e6:,.0f} MB "
                     f"(the tables of every operator above)")


def worker_libigl(V, F, repeat, rec):
    import igl

    def curvature():
        L = igl.cotmatrix(V, F)  # L_ij = (cot a + cot b) / 2
        A = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal()
        H = 0.5 * np.linalg.norm((L @ V) / A[:, None], axis=1)
        K = igl.gaussian_curvature(V, F) / A  # igl gives the angle deficit 2pi - sum(theta)
        return H, K

    rec.time("curvature", "libigl", curvature, repeat,
             keep=lambda r: {"curvature/libigl/H": r[0], "curvature/libigl/K": r[1]})

    def cotan_smoothing():
        X = V.copy()
        for _ in range(ITERATIONS):
            L = igl.cotmatrix(X, F)  # rebuilt from the current geometry every iteration
            X = X + 0.5 * (L @ X) / (-L.diagonal())[:, None]
        return X

    rec.time("cotan", "libigl", cotan_smoothing, repeat, keep=lambda r: {"cotan/libigl/X": r})


def worker_pymeshlab(V, F, repeat, rec):
    import pymeshlab

    def mesh_set():
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
        return ms

    state = {}

    def fresh():
        state["ms"] = mesh_set()

    def curvature():
        ms = state["ms"]
        ms.compute_scalar_by_discrete_curvature_per_vertex(curvaturetype="Mean Curvature")
        H = ms.current_mesh().vertex_scalar_array().copy()
        ms.compute_scalar_by_discrete_curvature_per_vertex(curvaturetype="Gaussian Curvature")
        return H, ms.current_mesh().vertex_scalar_array().copy()

    rec.time("curvature", "meshlab", curvature, repeat, before=fresh,
             keep=lambda r: {"curvature/meshlab/H": r[0], "curvature/meshlab/K": r[1]})

    def cotan_smoothing():
        ms = state["ms"]
        ms.apply_coord_laplacian_smoothing(stepsmoothnum=ITERATIONS, cotangentweight=True)
        return ms.current_mesh().vertex_matrix().copy()

    rec.time("cotan", "meshlab", cotan_smoothing, repeat, before=fresh,
             keep=lambda r: {"cotan/meshlab/X": r})


def _load_open3d():
    # open3d's wheel links libusb-1.0, which minimal Linux images do not have; libusb-package ships it.
    try:
        import ctypes
        import glob

        import libusb_package

        for path in glob.glob(os.path.join(os.path.dirname(libusb_package.__file__), "libusb-1.0*.so*")):
            ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
            break
    except (ImportError, OSError):
        pass
    import open3d

    return open3d


def worker_open3d(V, F, repeat, rec):
    o3d = _load_open3d()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V),
                                     o3d.utility.Vector3iVector(F.astype(np.int32)))
    rec.time("uniform", "open3d_simple",
             lambda: np.asarray(mesh.filter_smooth_simple(number_of_iterations=ITERATIONS).vertices),
             repeat, keep=lambda r: {"uniform/open3d_simple/X": r})
    rec.time("uniform", "open3d_laplacian",
             lambda: np.asarray(mesh.filter_smooth_laplacian(number_of_iterations=ITERATIONS,
                                                             lambda_filter=0.5).vertices),
             repeat, keep=lambda r: {"uniform/open3d_laplacian/X": r})


def worker_trimesh(V, F, repeat, rec):
    import trimesh

    state = {}

    def fresh():
        state["mesh"] = trimesh.Trimesh(V.copy(), F, process=False)

    def smooth():
        mesh = trimesh.smoothing.filter_laplacian(state["mesh"], lamb=0.5, iterations=ITERATIONS,
                                                  implicit_time_integration=False, volume_constraint=False)
        return np.array(mesh.vertices)

    rec.time("uniform", "trimesh", smooth, repeat, before=fresh, keep=lambda r: {"uniform/trimesh/X": r})


WORKER_FUNCTIONS = {
    "lapis": (worker_lapis, None),
    "libigl": (worker_libigl, "igl"),
    "pymeshlab": (worker_pymeshlab, "pymeshlab"),
    "open3d": (worker_open3d, "open3d"),
    "trimesh": (worker_trimesh, "trimesh"),
}


def run_worker(name, size, repeat, outdir, warm_mb, warmup=0):
    rec = Recorder(name, outdir, warmup)
    function, module = WORKER_FUNCTIONS[name]
    if module is not None:
        try:
            _load_open3d() if name == "open3d" else __import__(module)
        except Exception as error:  # ImportError, or a binary wheel that does not load here
            rec.save(skipped=f"{name} not available ({type(error).__name__}: {error}); {INSTALL_HINT}")
            return
    V, F = make_torus(size)
    warm_memory(warm_mb)
    function(V, F, repeat, rec)
    rec.save()


# -- the orchestrator -------------------------------------------------------------------------------

IMPL_LABELS = {
    "lapis_op": "Lapis operator(s), cold",
    "lapis_op_cached": "Lapis operator(s), topology cached",
    "lapis_op_edit": "Lapis operator, Edit Mode, topology cached",
    "lapis_core": "Lapis numpy core (incl. topology)",
    "libigl": "libigl",
    "meshlab": "MeshLab (pymeshlab)",
    "open3d_simple": "Open3D filter_smooth_simple",
    "open3d_laplacian": "Open3D filter_smooth_laplacian",
    "trimesh": "trimesh filter_laplacian",
    "blender_smooth": "Blender mesh.vertices_smooth",
}
IMPL_DETAIL = {
    ("curvature", "lapis_op"): "2 calls: kind MEAN, GAUSSIAN",
    ("curvature", "libigl"): "cotmatrix+massmatrix+gaussian_curvature",
    ("curvature", "meshlab"): "discrete curvature, mean+Gaussian",
    ("cotan", "libigl"): "cotmatrix rebuilt each iteration",
    ("cotan", "meshlab"): "coord Laplacian, cotangent weights",
    ("uniform", "blender_smooth"): "factor 0.5, Edit Mode",
    ("uniform", "lapis_op_edit"): "all selected",
    ("cotan", "lapis_op_edit"): "all selected",
}

# (key, reference key, tolerance, what is compared). Tolerance on max|a-b| / max|b|; None = report only.
CHECKS = [
    ("curvature/libigl/H", "curvature/lapis_core/H", 1e-9, "libigl H = 0.5|M^-1 L V| (barycentric) vs Lapis H"),
    ("curvature/libigl/K", "curvature/lapis_core/K", 1e-9, "libigl angle deficit / barycentric area vs Lapis K"),
    ("curvature/lapis_op/H", "curvature/lapis_core/H", 1e-6, "Lapis operator (float32 attribute) vs core H"),
    ("curvature/lapis_op/K", "curvature/lapis_core/K", 1e-6, "Lapis operator (float32 attribute) vs core K"),
    ("curvature/meshlab/K", "ref/voronoi/K", None, "MeshLab Gaussian vs Lapis K with mixed Voronoi area"),
    ("curvature/meshlab/H", "ref/voronoi/H", None, "MeshLab mean vs Lapis H with mixed Voronoi area"),
    ("cotan/libigl/X", "cotan/lapis_core/X", 1e-9, "libigl x += 0.5 L x / (-diag L) vs Lapis cotan smoothing"),
    ("cotan/lapis_op/X", "cotan/lapis_core/X", 1e-6, "Lapis operator (float32 positions) vs core"),
    ("cotan/meshlab/X", "cotan/lapis_core/X", None, "MeshLab cotangent smoothing vs Lapis (step 0.5)"),
    ("cotan/meshlab/X", "ref/cotan_full/X", None, "MeshLab cotangent smoothing vs Lapis (step 1)"),
    ("uniform/open3d_simple/X", "ref/simple/X", 1e-9,
     "Open3D simple (x + sum x_i)/(N+1) vs Lapis uniform, step 1, weights N/(N+1)"),
    ("uniform/open3d_laplacian/X", "uniform/lapis_core/X", None, "Open3D Laplacian (lambda 0.5) vs Lapis uniform"),
    ("uniform/trimesh/X", "uniform/lapis_core/X", 1e-9, "trimesh (equal weights, no volume constraint) vs Lapis"),
    ("uniform/lapis_op/X", "uniform/lapis_core/X", 1e-6, "Lapis operator (float32 positions) vs core"),
    ("uniform/lapis_op_edit/X", "uniform/lapis_core/X", 1e-6, "Lapis operator in Edit Mode vs core"),
    ("cotan/lapis_op_edit/X", "cotan/lapis_core/X", 1e-6, "Lapis operator in Edit Mode vs core"),
    ("uniform/blender_smooth/X", "uniform/lapis_core/X", 1e-5,
     "Blender vertices_smooth(factor 0.5) = x + 0.5 L_U (float32) vs Lapis uniform"),
    ("enhance/lapis_op/X", "enhance/lapis_core/X", 1e-6, "Lapis operator (float32 positions) vs core"),
]


def relative_difference(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return float("inf")
    scale = float(np.abs(b).max()) if b.size else 1.0
    return float(np.abs(a - b).max() / (scale or 1.0)) if b.size else 0.0


def _merged_rows(rows):
    """One row per (operation, implementation) from the rows of every round: the best and the
    median of all their times, the highest peak."""
    merged = {}
    for row in rows:
        key = (row["op"], row["impl"])
        if key not in merged:
            merged[key] = {"op": row["op"], "impl": row["impl"], "times": [], "peak_mb": None}
        merged[key]["times"] += row["times"]
        if row["peak_mb"] is not None:
            merged[key]["peak_mb"] = max(merged[key]["peak_mb"] or 0.0, row["peak_mb"])
    for row in merged.values():
        row["seconds"], row["median_seconds"] = min(row["times"]), float(np.median(row["times"]))
    return list(merged.values())


def run_size(size, args, python):
    """Run every worker on one torus, ``args.rounds`` times in turn (so that each implementation
    samples the machine's slow and fast spells alike); return (rows, arrays, skipped messages,
    notes, failures)."""
    rows, arrays, skipped, notes, failures = [], {}, [], [], []
    workers = list(args.workers)
    with tempfile.TemporaryDirectory(prefix="lapis-bench-") as outdir:
        for _ in range(args.rounds):
            for name in list(workers):
                cmd = [python if name != "lapis" else sys.executable, os.path.abspath(__file__),
                       "--worker", name, "--size", str(size), "--repeat", str(args.repeat),
                       "--outdir", outdir, "--warm-mb", str(args.warm_mb), "--warmup", str(args.warmup)]
                proc = subprocess.run(cmd, cwd=REPO_ROOT)
                result = os.path.join(outdir, f"{name}.json")
                if proc.returncode != 0 or not os.path.exists(result):
                    failures.append(f"{name}: worker failed (exit {proc.returncode})")
                    workers.remove(name)
                    continue
                with open(result) as f:
                    report = json.load(f)
                os.remove(result)
                if report["skipped"]:
                    skipped.append(report["skipped"])
                    workers.remove(name)
                    continue
                rows += report["rows"]
                notes += [note for note in report["notes"] if note not in notes]
                with np.load(os.path.join(outdir, f"{name}.npz")) as data:
                    for k in data.files:
                        arrays.setdefault(k, data[k])  # the same numbers every round: the first kept
    return _merged_rows(rows), arrays, skipped, notes, failures


def fmt_seconds(s):
    return f"{s:8.3f}" if s is not None else "       -"


def print_size_table(size, rows):
    major, minor = torus_grid(size)
    n, m = major * minor, 2 * major * minor
    print(f"\n=== torus {n:,} vertices, {m:,} triangles ({major} x {minor}) ===")
    header = (f"{'operation':<36} {'implementation':<62} {'time s':>8} {'median':>8} {'peak MB':>8} "
              f"{'op/this':>8}  target (median ratio)")
    print(header)
    print("-" * len(header))
    summary = {}
    for op, title in OPERATIONS.items():
        op_rows = [r for r in rows if r["op"] == op]
        if not op_rows:
            continue
        by_impl = {r["impl"]: r for r in op_rows}
        lapis = by_impl.get("lapis_op") or by_impl.get("lapis_core")
        order = [k for k in IMPL_LABELS if k in by_impl]
        for i, impl in enumerate(order):
            r = by_impl[impl]
            label = IMPL_LABELS[impl]
            detail = IMPL_DETAIL.get((op, impl))
            if detail:
                label = f"{label} ({detail})"
            ratio = lapis["seconds"] / r["seconds"] if lapis and r["seconds"] > 0 else None
            target = ""
            if op in TARGETS and TARGETS[op][0] == impl and "lapis_op" in by_impl:
                limit = TARGETS[op][1]
                target = f"<= {limit:.2f} {'met' if ratio <= limit else 'NOT MET'}"
                medians = lapis.get("median_seconds"), r.get("median_seconds")
                if None not in medians and medians[1] > 0:
                    target += f" ({medians[0] / medians[1]:.2f})"
                summary[op] = (ratio, limit)
            peak = f"{r['peak_mb']:8.0f}" if r["peak_mb"] is not None else "       -"
            print(f"{title if i == 0 else '':<36} {label[:62]:<62} {fmt_seconds(r['seconds'])} "
                  f"{fmt_seconds(r.get('median_seconds'))} {peak} "
                  f"{(f'{ratio:8.2f}' if ratio is not None else '       -')}  {target}")
    lapis_peaks = [r["peak_mb"] for r in rows if r["impl"] == "lapis_op" and r["peak_mb"] is not None]
    if lapis_peaks:
        worst = max(lapis_peaks)
        verdict = "met" if worst <= MEMORY_LIMIT_MB else "NOT MET"
        print(f"peak memory of a Lapis operator call above the mesh: {worst:.0f} MB "
              f"(target <= {MEMORY_LIMIT_MB:.0f} MB at 1M vertices: {verdict if size >= 1_000_000 else 'n/a'})")
    return summary


def print_checks(arrays):
    """Print every applicable check; return the number of failed must-match checks."""
    failed = 0
    print("numerical checks (max |a - b| / max |b|):")
    for key, ref, tol, what in CHECKS:
        if key not in arrays or ref not in arrays:
            continue
        d = relative_difference(arrays[key], arrays[ref])
        if tol is None:
            verdict = "same definition (agrees to 1e-6)" if d <= 1e-6 else "definitions differ: shown, not required"
        elif d <= tol:
            verdict = f"OK (<= {tol:g})"
        else:
            verdict = f"FAILED (> {tol:g})"
            failed += 1
        print(f"  {d:9.2e}  {what}: {verdict}")
    return failed


def print_linearity(per_size):
    sizes = sorted(per_size)
    if len(sizes) < 2:
        return
    small, large = sizes[-2], sizes[-1]
    factor = large / small
    limit = LINEARITY_LIMIT * factor / 10.0
    print(f"\n=== linearity: time({large:,}) / time({small:,}), sizes x{factor:g}, target <= {limit:g} ===")
    t_small = {(r["op"], r["impl"]): r["seconds"] for r in per_size[small]}
    for r in per_size[large]:
        key = (r["op"], r["impl"])
        if key in t_small and t_small[key] > 0:
            ratio = r["seconds"] / t_small[key]
            mark = ""
            if r["impl"].startswith("lapis_op"):
                mark = ("met" if ratio <= limit else "NOT MET") if small >= 100_000 else "(target: 1M/100k)"
            print(f"  {OPERATIONS[r['op']]:<36} {IMPL_LABELS[r['impl']]:<40} {ratio:6.1f}  {mark}")


def machine_description():
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    mem = _status_mb("VmRSS")
    try:
        with open("/proc/meminfo") as f:
            mem = int(f.readline().split()[1]) / 1024 / 1024
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB; Python {platform.python_version()}, numpy {np.__version__}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="10k,100k,1M", help="comma-separated vertex counts (10k,100k,1M)")
    parser.add_argument("--repeat", type=int, default=None, help="timed runs per row and round (default 3)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="run every worker this many times in turn (default 1); a row's best and median "
                             "are of all its rounds' runs")
    parser.add_argument("--quick", action="store_true",
                        help="smoke mode for CI: one tiny torus (2k vertices), one run per row")
    parser.add_argument("--workers", default=",".join(WORKERS), help="subset of " + ",".join(WORKERS))
    parser.add_argument("--peer-python", default=sys.executable,
                        help="Python that runs the peers (e.g. a Python 3.11 venv); Lapis runs in this one")
    parser.add_argument("--warm-mb", type=int, default=None,
                        help="memory each worker touches once before timing (default 3072, quick 0)")
    parser.add_argument("--warmup", type=int, default=None,
                        help="untimed calls of every row before its timed ones, for every implementation "
                             "(default 1, quick 0): a process's first calls pay for growing its heap")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--size", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--outdir", help=argparse.SUPPRESS)
    bpy = sys.modules.get("bpy")
    if argv is None and bpy is not None and getattr(bpy.app, "binary_path", ""):
        # Inside a Blender binary sys.executable is its bundled Python, without bpy: no worker starts.
        parser.exit(2, "benchmark.py: run it with a Python that has the bpy module (bash scripts/benchmark.sh, "
                       "or python scripts/benchmark.py), not inside blender --python\n")
    args = parser.parse_args(argv)
    if args.repeat is None:
        args.repeat = 1 if args.quick else 3
    if args.warmup is None:
        args.warmup = 0 if args.quick else 1
    if args.rounds < 1 or args.repeat < 1 or args.warmup < 0:
        parser.error("--repeat and --rounds must be at least 1, --warmup at least 0")
    if args.warm_mb is None:
        args.warm_mb = 0 if args.quick else 3072
    if args.worker:
        run_worker(args.worker, args.size, args.repeat, args.outdir, args.warm_mb, args.warmup)
        sys.stdout.flush()
        os._exit(0)  # results are saved; skip interpreter teardown (bpy 4.2 can crash in it)

    sizes = [2_000] if args.quick else [parse_size(s) for s in args.sizes.split(",") if s.strip()]
    args.workers = [w.strip() for w in args.workers.split(",") if w.strip()]
    print(f"Lapis benchmark: {machine_description()}")
    rounds = f" in each of {args.rounds} rounds, the implementations in turn" if args.rounds > 1 else ""
    warmup = f" after {args.warmup} untimed" if args.warmup else ""
    print(f"sizes {', '.join(f'{s:,}' for s in sizes)}; best (and median) of {args.repeat}{warmup}{rounds}; "
          f"smoothing {ITERATIONS} iterations, step 0.5")
    failed, per_size = 0, {}
    for size in sizes:
        print(f"\n--- running torus of about {size:,} vertices ---", flush=True)
        rows, arrays, skipped, notes, failures = run_size(size, args, args.peer_python)
        per_size[size] = rows
        print_size_table(size, rows)
        for message in skipped:
            print(f"skipped: {message}")
        for message in notes:
            print(f"note: {message}")
        for message in failures:
            print(f"FAILED: {message}")
        failed += len(failures) + print_checks(arrays)
    print_linearity(per_size)
    if failed:
        print(f"\n{failed} numerical check(s) or worker(s) FAILED")
        return 1
    print("\nall numerical checks that must agree did")
    return 0


if __name__ == "__main__":
    sys.exit(main())

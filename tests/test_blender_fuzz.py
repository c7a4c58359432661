"""Defects combined: seeded random meshes with several kinds of damage at once, through every operator.

The robustness tests (test_blender_robustness.py) take one defect at a time. Scans have several:
holes and flipped faces and a glued vertex in one mesh. Each case here builds a small mesh (an
icosphere, an open quad grid or a jittered triangle grid), damages it in the listed ways and runs
every operator that changes data, in Object Mode and, for smoothing and enhancement, in Edit Mode
on all vertices. The rules of issue 4 must hold every time: no traceback, FINISHED with only finite
numbers written and the element counts unchanged, or a refusal that leaves positions and attributes
as they were. (Run with many more seeds while developing: ``LAPIS_FUZZ_SEEDS=200``, and
``LAPIS_FUZZ_FIRST_SEED=5000`` for combinations other than the usual seeds 1000, 1001, ….)
"""

import os

import numpy as np
import pytest

from blender_fixtures import add_mesh, bpy, positions, scene  # noqa: F401
from addon.core.primitives import grid_plane, icosphere

OPERATORS = [
    ("lapis_curvature", dict(kind="UNIFORM_MEAN")),
    ("lapis_curvature", dict(kind="MEAN", area="VORONOI")),
    ("lapis_curvature", dict(kind="MEAN", signed=True)),
    ("lapis_curvature", dict(kind="GAUSSIAN")),
    ("lapis_principal_curvatures", dict()),
    ("lapis_smooth", dict(method="UNIFORM")),
    ("lapis_smooth", dict(method="COTAN")),
    ("lapis_smooth", dict(method="COTAN", clamp_weights=True)),
    ("lapis_enhance", dict(method="UNIFORM")),
    ("lapis_enhance", dict(method="COTAN", alpha=5.0)),
    ("lapis_enhance_repair", dict()),
]
EDIT_MODE_OPERATORS = {"lapis_smooth", "lapis_enhance"}

DEFECTS = ("holes", "flipped", "duplicate_faces", "glued_vertex", "coincident", "collinear", "isolated",
           "ngon", "scale", "nan")
#: Every defect at least twice, in different company and on different base meshes.
CASES = [
    ("holes", "flipped", "duplicate_faces"),
    ("glued_vertex", "coincident", "isolated"),
    ("collinear", "ngon", "scale"),
    ("nan", "holes", "glued_vertex"),
    ("flipped", "glued_vertex", "ngon", "duplicate_faces"),
    ("coincident", "collinear", "isolated", "scale"),
    ("holes", "duplicate_faces", "coincident", "ngon", "nan"),
    ("flipped", "collinear", "isolated", "glued_vertex", "scale", "holes"),
]
EXTRA_SEEDS = int(os.environ.get("LAPIS_FUZZ_SEEDS", "0"))
FIRST_SEED = int(os.environ.get("LAPIS_FUZZ_FIRST_SEED", "1000"))


def _quad_grid(k, rng):
    xs, ys = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
    V = np.stack([xs.ravel(), ys.ravel(), 0.1 * rng.standard_normal(xs.size)], axis=1).astype(float)
    F = [[i * (k + 1) + j, i * (k + 1) + j + 1, (i + 1) * (k + 1) + j + 1, (i + 1) * (k + 1) + j]
         for i in range(k) for j in range(k)]
    return V, F


def damaged_mesh(seed, defects):
    """``(V (n,3), polygons)``: base mesh ``seed % 3`` with ``defects`` applied (random where and how much)."""
    rng = np.random.default_rng(seed)
    base = seed % 3
    if base == 0:
        V, F = icosphere(1 + seed % 2)
        V = V * (1 + 0.05 * rng.standard_normal((len(V), 1)))
    elif base == 1:
        V, F = _quad_grid(3 + seed % 4, rng)
    else:
        V, F = grid_plane(4 + seed % 3, 3 + seed % 4, jitter=0.2)
        V = np.array(V, dtype=float)
        V[:, 2] = 0.2 * rng.standard_normal(len(V))
    V = np.array(V, dtype=float)
    F = [list(map(int, f)) for f in F]
    if "holes" in defects:
        keep = rng.random(len(F)) > 0.15
        keep[0] = True
        F = [f for f, k in zip(F, keep) if k]
    if "flipped" in defects:
        for i in rng.choice(len(F), max(1, len(F) // 8), replace=False):
            F[i] = F[i][::-1]
    if "duplicate_faces" in defects:  # non-manifold edges, the copies in either orientation
        for n, i in enumerate(rng.choice(len(F), min(3, len(F)), replace=False)):
            F.append(list(F[i]) if n % 2 else F[i][::-1])
    if "glued_vertex" in defects:  # two distant vertices made one: a bow-tie or non-manifold edges
        a, b = rng.choice(len(V), 2, replace=False)
        F = [[a if v == b else v for v in f] for f in F]
    if "coincident" in defects:
        f = F[int(rng.integers(len(F)))]
        V[f[1]] = V[f[0]]
    if "collinear" in defects:
        f = F[int(rng.integers(len(F)))]
        V[f[2]] = 0.5 * (V[f[0]] + V[f[1]])
    if "isolated" in defects:
        V = np.vstack([V, rng.standard_normal((3, 3))])
    if "ngon" in defects:  # a separate polygon of 5-8 corners, concave half the time, not planar
        s = 5 + seed % 4
        t = np.linspace(0.0, 2 * np.pi, s, endpoint=False)
        r = 1.0 + (0.6 * rng.random(s) if seed % 2 else 0.0)
        P = np.stack([5 + r * np.cos(t), r * np.sin(t), 0.2 * rng.standard_normal(s)], axis=1)
        F.append(list(range(len(V), len(V) + s)))
        V = np.vstack([V, P])
    if "scale" in defects:
        V = V * (1e-5 if seed % 2 else 1e5)
    if "nan" in defects:
        V[int(rng.integers(len(V)))] = np.nan
    # A polygon that repeats a vertex (the glued vertex can make one) is dropped: from_pydata
    # cannot build it. Scripts can, and test_blender_robustness covers those separately.
    F = [f for f in F if len(set(f)) == len(f)]
    return V, F


def _point_attributes(obj):
    out = {}
    for a in obj.data.attributes:
        if a.domain == "POINT" and a.data_type in {"FLOAT", "FLOAT_COLOR"}:
            colour = a.data_type == "FLOAT_COLOR"
            buf = np.empty(len(a.data) * (4 if colour else 1), dtype=np.float32)
            a.data.foreach_get("color" if colour else "value", buf)
            out[a.name] = buf
    return out


def _check_every_operator(V, F, label):
    for op, props in OPERATORS:
        for mode in ("OBJECT", "EDIT") if op in EDIT_MODE_OPERATORS else ("OBJECT",):
            bpy.ops.wm.read_factory_settings(use_empty=True)
            obj = add_mesh("damaged", V, F)
            counts = (len(obj.data.vertices), len(obj.data.polygons))
            before, attributes_before = positions(obj), _point_attributes(obj)
            if mode == "EDIT":
                bpy.ops.object.mode_set(mode="EDIT")
                bpy.ops.mesh.select_all(action="SELECT")
            error = None
            try:
                result = getattr(bpy.ops.mesh, op)("EXEC_DEFAULT", **props)
            except RuntimeError as e:  # an ERROR report reaches a script as RuntimeError
                result, error = {"CANCELLED"}, str(e)
            if mode == "EDIT":
                bpy.ops.object.mode_set(mode="OBJECT")
            where = f"{label}: {op} {props} in {mode} mode"
            assert error is None or ("Traceback" not in error and "Python:" not in error), f"{where}: {error}"
            assert (len(obj.data.vertices), len(obj.data.polygons)) == counts, where
            after, attributes_after = positions(obj), _point_attributes(obj)
            if result != {"FINISHED"}:
                assert error, f"{where}: canceled without saying why"
                np.testing.assert_array_equal(after, before, err_msg=f"{where}: refused ({error}) but moved")
                assert attributes_after.keys() == attributes_before.keys(), f"{where}: refused but wrote"
                continue
            assert np.isfinite(after).all(), f"{where}: non-finite positions"
            for name, values in attributes_after.items():
                assert np.isfinite(values).all(), f"{where}: non-finite '{name}'"


@pytest.mark.parametrize("case", range(len(CASES)))
def test_combined_defects_through_every_operator(scene, case):
    defects = CASES[case]
    V, F = damaged_mesh(case, defects)
    _check_every_operator(V, F, f"case {case} {defects}")
    if "nan" in defects:  # the refusal was exercised, not skipped
        with pytest.raises(RuntimeError, match="NaN or infinite"):
            bpy.ops.wm.read_factory_settings(use_empty=True)
            add_mesh("damaged", V, F)
            bpy.ops.mesh.lapis_curvature("EXEC_DEFAULT", kind="MEAN")


def test_cases_cover_every_defect():
    assert all(sum(d in case for case in CASES) >= 2 for d in DEFECTS)


@pytest.mark.skipif(not EXTRA_SEEDS, reason="set LAPIS_FUZZ_SEEDS=N for N random combinations")
@pytest.mark.parametrize("seed", range(EXTRA_SEEDS))
def test_random_defect_combinations(scene, seed):
    seed += FIRST_SEED
    rng = np.random.default_rng(seed)
    defects = tuple(d for d in DEFECTS if rng.random() < (0.08 if d == "nan" else 0.3))
    V, F = damaged_mesh(seed, defects)
    _check_every_operator(V, F, f"seed {seed} {defects}")

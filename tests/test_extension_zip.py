"""The built zip installs into a clean user extension repository, works, disables, re-enables and uninstalls."""

import os
import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("bpy")

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

INSTALL_SCRIPT = textwrap.dedent(r"""
    import sys
    import bpy
    import addon_utils
    zip_path = sys.argv[1]
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    module = "bl_ext.user_default.lapis"
    assert hasattr(bpy.types, "MESH_OT_lapis_curvature"), "not registered after install"
    assert module in {m.__name__ for m in addon_utils.modules()}, "module not found"
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3)
    obj = bpy.context.active_object
    for kind in ("UNIFORM_MEAN", "MEAN", "GAUSSIAN"):
        assert bpy.ops.mesh.lapis_curvature(kind=kind) == {"FINISHED"}
    assert bpy.ops.mesh.lapis_smooth(method="COTAN") == {"FINISHED"}
    assert bpy.ops.mesh.lapis_enhance(method="UNIFORM") == {"FINISHED"}
    names = set(obj.data.attributes.keys())
    assert {"mean_curvature_uniform", "mean_curvature", "gaussian_curvature", "gaussian_curvature_color"} <= names
    for _ in range(2):
        addon_utils.disable(module, default_set=True)
        assert not hasattr(bpy.types, "MESH_OT_lapis_curvature"), "still registered after disable"
        assert not hasattr(bpy.types.Scene, "lapis"), "scene settings left behind"
        addon_utils.enable(module, default_set=True)
        assert hasattr(bpy.types, "MESH_OT_lapis_smooth"), "not registered after re-enable"
    addon_utils.disable(module, default_set=True)
    repo_index = [r.module for r in bpy.context.preferences.extensions.repos].index("user_default")
    bpy.ops.extensions.package_uninstall(repo_index=repo_index, pkg_id="lapis")
    assert module not in {m.__name__ for m in addon_utils.modules(refresh=True)}, "still installed"
    print("ZIP-INSTALL-OK")
""")


def test_zip_installs_runs_and_uninstalls(tmp_path):
    build = subprocess.run([sys.executable, os.path.join(REPO_ROOT, "scripts", "build_extension.py"),
                            "--output-dir", str(tmp_path / "dist")], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    zip_path = build.stdout.strip().splitlines()[-1]
    assert os.path.isfile(zip_path)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    # Run outside the checkout so the installed extension, not the source tree, is what gets imported.
    result = subprocess.run([sys.executable, str(script), zip_path], capture_output=True, text=True,
                            env=env, cwd=tmp_path, timeout=300)
    assert "ZIP-INSTALL-OK" in result.stdout, result.stdout[-3000:] + result.stderr[-3000:]


def test_only_the_package_modules_are_staged(tmp_path):
    sys.path.insert(0, os.path.join(REPO_ROOT, "scripts"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    package = tmp_path / "addon"
    (package / "core" / "__pycache__").mkdir(parents=True)
    for name in ("__init__.py", "core/__init__.py", "core/curvature.py", "core/curvature.py.orig",
                 "core/.curvature.py.swp", "core/__pycache__/curvature.cpython-313.pyc", "notes.txt"):
        (package / name).write_text("#")
    out = tmp_path / "stage"
    build_extension.stage(str(out), package=str(package))
    staged = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert staged == ["LICENSE", "__init__.py", "blender_manifest.toml", "core/__init__.py", "core/curvature.py"]
    assert "GNU GENERAL PUBLIC LICENSE" in (out / "LICENSE").read_text()

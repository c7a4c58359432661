"""Build the installable extension zip: ``python scripts/build_extension.py [--output-dir dist]``.

Lays the zip out as ``blender --command extension build`` does: the manifest
and the package's files at the zip root. Uses Blender's own extension tool
(from a ``BLENDER`` binary, or from the ``bpy`` module's bundled
``blender_ext.py``) when available so the manifest is validated; otherwise
writes the same layout with :mod:`zipfile`. Prints the zip's path.
"""

import argparse
import glob
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MANIFEST = os.path.join(REPO_ROOT, "blender_manifest.toml")
PACKAGE = os.path.join(REPO_ROOT, "addon")
LICENSE = os.path.join(REPO_ROOT, "LICENSE")


def _bundled_extension_tool():
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        hits = glob.glob(os.path.join(location, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py"))
        if hits:
            return hits[0]
    return None


def _not_python(folder, names):
    """Everything but the package's Python modules (it has nothing else): no caches, and no
    stray editor or merge files (``core.py.orig``) that a copy of the folder would ship."""
    return [name for name in names if name.startswith(".") or name == "__pycache__"
            or (not name.endswith(".py") and not os.path.isdir(os.path.join(folder, name)))]


def stage(directory, package=PACKAGE):
    """Copy the package's modules, the manifest and the license into ``directory`` (the zip's root)."""
    shutil.copytree(package, directory, dirs_exist_ok=True, ignore=_not_python)
    shutil.copy2(MANIFEST, os.path.join(directory, "blender_manifest.toml"))
    shutil.copy2(LICENSE, os.path.join(directory, "LICENSE"))  # (GPL-3.0 §4: the license goes with the program)


def build(output_dir):
    with open(MANIFEST, "rb") as f:
        manifest = tomllib.load(f)
    os.makedirs(output_dir, exist_ok=True)
    zip_path = os.path.join(output_dir, f"{manifest['id']}-{manifest['version']}.zip")
    with tempfile.TemporaryDirectory() as tmp:
        source = os.path.join(tmp, manifest["id"])
        stage(source)
        blender = os.environ.get("BLENDER")
        tool = _bundled_extension_tool()
        if blender:
            command = [blender, "--background", "--factory-startup", "--command", "extension", "build",
                       "--source-dir", source, "--output-filepath", zip_path]
        elif tool:
            command = [sys.executable, tool, "build", "--source-dir", source, "--output-filepath", zip_path]
        else:
            command = None
        if command:
            result = subprocess.run(command, capture_output=True, text=True)
            if result.returncode != 0 or not os.path.exists(zip_path):
                sys.exit(f"extension build failed:\n{result.stdout}{result.stderr}")
        else:
            with zipfile.ZipFile(zip_path, "w", zipfile.ZIP_DEFLATED) as z:
                for root, _, files in os.walk(source):
                    for name in sorted(files):
                        full = os.path.join(root, name)
                        z.write(full, os.path.relpath(full, source))
    return zip_path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", default=os.path.join(REPO_ROOT, "dist"))
    args = parser.parse_args(_own_arguments() if argv is None else argv)
    print(build(args.output_dir))


def _own_arguments():
    """The script's arguments: after ``--`` when there is one (``blender --background --python
    build_extension.py -- --output-dir dist``: what comes before it is Blender's), else all."""
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


if __name__ == "__main__":
    main()

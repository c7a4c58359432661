"""Live enhancement speed: updates per second while α is dragged, through Blender.

    python scripts/benchmark_live.py [--vertices 100000] [--updates 60]
    blender --background --python scripts/benchmark_live.py -- [...]

One update = blend the cached smoothed mesh with a new α, write the
positions to the Blender mesh, and let the depsgraph re-evaluate it (what a
viewport redraw needs). The target (issue 8) is ≥ 20 updates/s at 100k
vertices. ``--curvature`` also recomputes and recolors the shown mean curvature at
every update (the sidebar's "Live Curvature Colors").
"""

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _lapis import REPO_ROOT, ensure_lapis, script_args  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vertices", type=int, default=100_000)
    parser.add_argument("--updates", type=int, default=60)
    parser.add_argument("--curvature", action="store_true",
                        help="recompute the mean curvature colors at every update too")
    parser.add_argument("--color-range", "--colour-range", dest="colour_range", action="store_true",
                        help="drag the sidebar's color range instead of alpha (recoloring only)")
    args = parser.parse_args(script_args())

    import bpy
    import numpy as np

    ensure_lapis()
    sys.path.insert(0, REPO_ROOT)
    from addon.blender.live import LiveEnhancement
    from addon.blender.mesh_io import read_mesh
    from addon.core.primitives import torus
    from addon.core.smoothing import smooth
    from addon.operators.curvature import recolor_from_settings, recompute_shown_curvature

    bpy.ops.wm.read_factory_settings(use_empty=True)
    side = int(math.sqrt(args.vertices / 4))
    V, F = torus(4 * side, side)
    mesh = bpy.data.meshes.new("Torus")
    mesh.vertices.add(len(V))
    mesh.vertices.foreach_set("co", V.astype(np.float32).ravel())
    mesh.loops.add(F.size)
    mesh.loops.foreach_set("vertex_index", F.astype(np.int32).ravel())
    mesh.polygons.add(len(F))
    mesh.polygons.foreach_set("loop_start", np.arange(0, F.size, 3, dtype=np.int32))
    mesh.update()
    obj = bpy.data.objects.new("Torus", mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    if args.curvature or args.colour_range:
        bpy.ops.mesh.lapis_curvature(kind="MEAN")
    rng = np.random.default_rng(0)  # a noisy torus, so that smoothing moves every vertex
    noisy = V + rng.normal(0, 1e-3, V.shape)
    mesh.vertices.foreach_set("co", noisy.astype(np.float32).ravel())
    mesh.update()
    data = read_mesh(obj)
    start = time.perf_counter()
    session = LiveEnhancement([data], [smooth(data.positions, data.topology, "COTAN", 10, 0.5)])
    setup = time.perf_counter() - start
    alphas = np.linspace(1.0, 3.0, args.updates)
    start = time.perf_counter()
    settings = bpy.context.scene.lapis
    for k, alpha in enumerate(alphas):
        if args.colour_range:
            settings.percentile = 1.0 + 20.0 * k / len(alphas)
            recolor_from_settings(bpy.context)  # what the message bus calls in the GUI
        else:
            blended = session.apply(alpha)
            if args.curvature:
                recompute_shown_curvature(bpy.context, session.targets, blended)
        bpy.context.view_layer.update()
    elapsed = time.perf_counter() - start
    rate = args.updates / elapsed
    what = ("color-range drag (recoloring)" if args.colour_range else
            "live enhancement with curvature colors" if args.curvature else "live enhancement")
    print(f"{what}, {len(V):,} vertices: setup (10 cotan iterations) {setup:.2f} s; "
          f"{args.updates} updates in {elapsed:.2f} s = {rate:.0f} updates/s "
          f"({1000 * elapsed / args.updates:.1f} ms each; target >= 20/s)")
    session.restore()


main()

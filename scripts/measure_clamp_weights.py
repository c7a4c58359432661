"""Does clamping negative cotan weights help? Flipped triangles after cotan enhancement, exact vs clamped.

    python scripts/measure_clamp_weights.py [data/bunny.obj ...]

Prints one table row per mesh and setting (the numbers in docs/robustness.md). Plain numpy, no bpy.
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

from addon.core import MeshTopology, smooth  # noqa: E402
from addon.core.clamped import negative_weight_edges, smooth_cotan_clamped, triangle_edges  # noqa: E402
from addon.core.enhancement import blend  # noqa: E402
from addon.core.quality import count_flipped_triangles  # noqa: E402
from reference import read_obj  # noqa: E402


def main(paths):
    print("| mesh | negative-weight edges / edges | iterations | alpha | flipped, exact | flipped, clamped |")
    print("|---|---|---|---|---|---|")
    for path in paths:
        V, P = read_obj(path)
        t = MeshTopology.from_polygons(len(V), P)
        neg, total = negative_weight_edges(V, t), len(triangle_edges(t)[0])
        for iterations, alpha in ((10, 2.0), (10, 3.0), (10, 5.0), (50, 2.0)):
            exact = blend(V, smooth(V, t, "COTAN", iterations, 0.5), alpha)
            clamp = blend(V, smooth_cotan_clamped(V, t, iterations, 0.5), alpha)
            print(f"| {os.path.basename(path)} | {neg:,} / {total:,} | {iterations} | {alpha:g} | "
                  f"{count_flipped_triangles(V, exact, t):,} | {count_flipped_triangles(V, clamp, t):,} |")
        for iterations in (10, 100):
            exact = smooth(V, t, "COTAN", iterations, 0.5)
            clamp = smooth_cotan_clamped(V, t, iterations, 0.5)
            print(f"| {os.path.basename(path)} (smoothing only) | | {iterations} | – | "
                  f"{count_flipped_triangles(V, exact, t):,} | {count_flipped_triangles(V, clamp, t):,} |")


if __name__ == "__main__":
    # (after "--" when there is one: blender --background --python measure_clamp_weights.py -- FILES)
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if "-h" in args or "--help" in args:
        print(__doc__.strip())
        sys.exit(0)
    options = [a for a in args if a.startswith("-")]
    missing = [a for a in args if not a.startswith("-") and not os.path.isfile(a)]
    if options or missing:
        print(f"measure_clamp_weights.py: error: {'unknown option ' + options[0] if options else 'no such file ' + missing[0]}"
              " (arguments: OBJ files)", file=sys.stderr)
        sys.exit(2)
    main(args or [os.path.join(ROOT, "data", "bunny.obj")])

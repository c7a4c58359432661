#!/usr/bin/env bash
# The main job on the bundled bunny: the three curvatures, 10 uniform smoothing iterations,
# and feature enhancement (10 Laplace-Beltrami iterations, alpha 2), all written under out/demo/.
#   bash scripts/demo.sh [extra lapis_batch.py arguments]
# Uses Blender 5.3 as a Python module (creates .venv/bpy-5.3 on first use), or $BLENDER if set.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$LAPIS_ROOT"

args=(data/bunny.obj --out out/demo --format ply --values npy,csv
      --step curvature:uniform --step curvature:mean --step curvature:gaussian --step save:curvature
      --step smooth:uniform,iterations=10 --step curvature:mean --step save:smoothed
      --step reload --step enhance:cotan,iterations=10,alpha=2 --step curvature:mean --step save:enhanced
      "$@")

if [ -n "${BLENDER:-}" ]; then
    "$BLENDER" --background --factory-startup --python-exit-code 1 --python scripts/lapis_batch.py -- "${args[@]}"
else
    "$(lapis_python 5.3)" scripts/lapis_batch.py "${args[@]}"
fi

#!/usr/bin/env bash
# Renders every README figure and writes docs/figures/measurements.json, README_snippet.md and docs/beyond.md.
#   bash scripts/figures.sh            # full quality, with docs/beyond.md (about 5 minutes on 2 cores)
#   bash scripts/figures.sh --only extras   # only the additions beyond the exercise (x1..x7)
#   bash scripts/figures.sh --quick    # low resolution preview
# Uses .venv/bpy-5.3 (created by scripts/env.sh, the test environment) and, when matplotlib or PIL cannot be
# imported there, pip-installs requirements/docs.txt (matplotlib, pillow) into that same environment.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
PY="$(lapis_python 5.3)"
if ! "$PY" -c "import matplotlib, PIL" >/dev/null 2>&1; then
    echo "figures: installing requirements/docs.txt into $(dirname "$(dirname "$PY")")" >&2
    "$PY" -m pip install --quiet --disable-pip-version-check -r "$LAPIS_ROOT/requirements/docs.txt" >&2
fi
cd "$LAPIS_ROOT"
exec "$PY" scripts/render_figures.py "$@"

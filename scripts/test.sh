#!/usr/bin/env bash
# Run the whole test suite against Blender 5.3 and the 4.2 LTS (the bpy modules from PyPI).
#   bash scripts/test.sh            the newest and the oldest supported version
#   bash scripts/test.sh 5.3 -k smooth    one version (5.3, 5.0, 4.5 or 4.2), extra pytest arguments
#   bash scripts/test.sh all        all four (CI runs the first command, then 5.0 and 4.5)
# With BLENDER=/path/to/blender set, the suite runs inside that Blender instead.
# Creates .venv/bpy-<version> on first use (about a minute each) and reuses it afterwards.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$LAPIS_ROOT"

versions=(5.3 4.2)
if [ $# -gt 0 ]; then
    case "$1" in
        5.3|5.0|4.5|4.2) versions=("$1"); shift ;;
        all) versions=(5.3 5.0 4.5 4.2); shift ;;
    esac
fi

if [ -n "${BLENDER:-}" ]; then
    echo "lapis: testing with $BLENDER"
    "$BLENDER" --background --factory-startup --python-exit-code 1 \
        --python scripts/run_tests_in_blender.py -- "$@"
    exit $?
fi

status=0
for version in "${versions[@]}"; do
    python="$(lapis_python "$version")"
    echo "lapis: tests on bpy $version ($("$python" -c 'import sys; print(sys.version.split()[0])'))"
    "$python" -m pytest "$@" || status=1
done
exit $status

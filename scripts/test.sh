#!/usr/bin/env bash
# Run the whole test suite against Blender 5.3 and the 4.2 LTS (the bpy modules from PyPI).
#   bash scripts/test.sh            both versions (what CI runs)
#   bash scripts/test.sh 5.3 -k smooth    one version, extra pytest arguments
# With BLENDER=/path/to/blender set, the suite runs inside that Blender instead.
# Creates .venv/bpy-<version> on first use (about a minute each) and reuses it afterwards.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$LAPIS_ROOT"

versions=(5.3 4.2)
if [ $# -gt 0 ] && { [ "$1" = 5.3 ] || [ "$1" = 4.2 ] || [ "$1" = all ]; }; then
    [ "$1" != all ] && versions=("$1")
    shift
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

#!/usr/bin/env bash
# Lapis against libigl, MeshLab, Open3D, trimesh and Blender, side by side, in one command:
#   bash scripts/benchmark.sh                    # 10k, 100k and 1M vertices (about 10 minutes)
#   bash scripts/benchmark.sh --sizes 100k --repeat 5
#   bash scripts/benchmark.sh --quick            # a few seconds
# Creates .venv/bench-5.3 (bpy 5.3 + the peers of requirements/benchmark.txt) once, like scripts/env.sh.
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"

lapis_bench_python() {
    local venv="$LAPIS_ROOT/.venv/bench-5.3"
    local reqs=("$LAPIS_ROOT/requirements/bpy-5.3.txt" "$LAPIS_ROOT/requirements/test.txt"
                "$LAPIS_ROOT/requirements/benchmark.txt")
    local stamp
    stamp="$(cat "${reqs[@]}" | sha256sum | cut -c1-16)"
    if [ ! -x "$venv/bin/python" ] || [ "$(cat "$venv/.lapis-stamp" 2>/dev/null)" != "$stamp" ]; then
        local base
        base="$(_lapis_base_python 5.3)" || { echo "no Python 3.13 found" >&2; return 1; }
        echo "lapis: creating $venv (bpy 5.3 + benchmark peers, one-time, a few minutes)" >&2
        rm -rf "$venv"
        "$base" -m venv "$venv"
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
            -r "${reqs[0]}" -r "${reqs[1]}" -r "${reqs[2]}" >&2
        echo "$stamp" > "$venv/.lapis-stamp"
    fi
    echo "$venv/bin/python"
}

python="$(lapis_bench_python)"
exec "$python" "$LAPIS_ROOT/scripts/benchmark.py" "$@"

# Sourced by the other scripts: creates (once) and reuses the virtual environments.
#   lapis_python 5.3|5.0|4.5|4.2   -> prints the path of a Python with that bpy, numpy and the test tools
# Environments live in .venv/bpy-<version>; they are rebuilt when a requirements file changes.
set -euo pipefail

LAPIS_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

_lapis_base_python() {
    case "$1" in
        5.3) if command -v pyenv >/dev/null 2>&1 && PYENV_VERSION=3.13.0 pyenv which python3.13 >/dev/null 2>&1; then
                 PYENV_VERSION=3.13.0 pyenv which python3.13
             else command -v python3.13; fi ;;
        4.2|4.5|5.0) if command -v pyenv >/dev/null 2>&1 && PYENV_VERSION=3.11.7 pyenv which python3.11 >/dev/null 2>&1; then
                 PYENV_VERSION=3.11.7 pyenv which python3.11
             else command -v python3.11; fi ;;
        *) echo "unknown Blender version '$1' (use 5.3, 5.0, 4.5 or 4.2)" >&2; return 2 ;;
    esac
}

lapis_python() {
    local version="$1"
    local venv="$LAPIS_ROOT/.venv/bpy-$version"
    local reqs=("$LAPIS_ROOT/requirements/bpy-$version.txt" "$LAPIS_ROOT/requirements/test.txt")
    local stamp
    stamp="$(cat "${reqs[@]}" | sha256sum | cut -c1-16)"
    if [ ! -x "$venv/bin/python" ] || [ "$(cat "$venv/.lapis-stamp" 2>/dev/null)" != "$stamp" ]; then
        local base
        base="$(_lapis_base_python "$version")" || { echo "no Python for bpy $version found" >&2; return 1; }
        echo "lapis: creating $venv (bpy $version, one-time, about a minute)" >&2
        rm -rf "$venv"
        "$base" -m venv "$venv"
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
        "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "${reqs[0]}" -r "${reqs[1]}" >&2
        echo "$stamp" > "$venv/.lapis-stamp"
    fi
    echo "$venv/bin/python"
}

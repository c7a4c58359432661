# Sourced by the other scripts: creates (once) and reuses the virtual environments.
#   lapis_python 5.3|5.0|4.5|4.2   -> prints the path of a Python with that bpy, numpy and the test tools
# Environments live in .venv/bpy-<version>; they are rebuilt when a requirements file changes.
set -euo pipefail

LAPIS_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

_lapis_pyenv_python() {
    # The newest pyenv-installed CPython of this minor version (3.13 -> 3.13.x), if pyenv has one.
    command -v pyenv >/dev/null 2>&1 || return 1
    local version
    version="$(pyenv versions --bare 2>/dev/null | grep -E "^${1//./\\.}\.[0-9]+$" | sort -V | tail -n 1)"
    [ -n "$version" ] && PYENV_VERSION="$version" pyenv which "python$1" 2>/dev/null
}

_lapis_base_python() {
    local minor
    case "$1" in
        5.3) minor=3.13 ;;
        4.2|4.5|5.0) minor=3.11 ;;
        *) echo "unknown Blender version '$1' (use 5.3, 5.0, 4.5 or 4.2)" >&2; return 2 ;;
    esac
    _lapis_pyenv_python "$minor" || command -v "python$minor" || {
        echo "bpy $1 needs Python $minor: install it (pyenv install $minor) or put python$minor on PATH" >&2
        return 1
    }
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

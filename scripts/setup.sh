#!/usr/bin/env bash
# Set up pfem-dolfinx for development, idempotently: Debian packages, a venv that sees
# them, and the package installed into it in editable mode. A second run only checks.
#   VENV=path   where the venv lives (default .venv; a Debian 13 root needs its own)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
packages=$(grep -v '^\s*#' docker/debian-packages.txt | xargs)

if [ -r /etc/debian_version ] && command -v dpkg-query >/dev/null; then
    missing=""
    for p in $packages; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" \
            || missing="$missing $p"
    done
    if [ -n "$missing" ]; then
        sudo=""
        [ "$(id -u)" -eq 0 ] || sudo="sudo"
        echo "setup: installing Debian packages:$missing"
        $sudo apt-get update -q
        DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends $missing
    fi
    python=/usr/bin/python3
else
    # Not Debian: dolfinx must come from conda-forge or the dolfinx Docker image.
    python=${PYTHON:-python3}
    if ! "$python" -c "import dolfinx, petsc4py, mpi4py, scipy" 2>/dev/null; then
        echo "setup: this is not Debian and $python cannot import dolfinx, petsc4py, mpi4py" >&2
        echo "       and scipy. Install them first, e.g. 'conda install -c conda-forge" >&2
        echo "       fenics-dolfinx mpich scipy matplotlib gmsh python-gmsh pytest', or use" >&2
        echo "       the dolfinx/dolfinx Docker image; then run this again." >&2
        exit 1
    fi
fi

# A venv made by another Python (or moved) cannot import the system dolfinx: remake it.
if ! "$VENV/bin/python" -c "import dolfinx" >/dev/null 2>&1; then
    echo "setup: creating $VENV (system site packages visible)"
    rm -rf "$VENV"
    "$python" -m venv --system-site-packages "$VENV"
fi

# Triangle's last source release (2020) ships C made by Cython 0.29, which Python 3.13
# and newer cannot compile (longintrepr.h is gone); made again from its core.pyx by a
# current Cython it builds. That Cython is fetched into a scratch folder, not the venv.
triangle_from_source() {
    local work status
    work=$(mktemp -d) || return 1
    (
        set -e
        "$VENV/bin/python" -m pip download -q --no-deps --no-binary :all: -d "$work" triangle
        tar -C "$work" -xzf "$work"/triangle-*.tar.gz
        src=$(ls -d "$work"/triangle-*/)
        if [ -f "$src/triangle/core.pyx" ]; then   # a later release may not need it
            "$VENV/bin/python" -m pip install -q --target "$work/cython" cython
            PYTHONPATH="$work/cython" "$VENV/bin/python" -m cython -3 "$src/triangle/core.pyx" \
                -o "$src/triangle/core.c"
        fi
        "$VENV/bin/python" -m pip install -q --no-build-isolation "$src"
        "$VENV/bin/python" -c "import triangle"
    ) >>"$VENV/triangle-build.log" 2>&1
    status=$?
    rm -rf "$work"
    return $status
}

stamp="$VENV/.pfem-dolfinx-installed"
want=$(cat pyproject.toml | sha256sum | cut -c1-16)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "setup: installing pfem-dolfinx into $VENV (editable, with the optional Triangle backend)"
    if ! "$VENV/bin/python" -m pip install -q --no-build-isolation -e ".[triangle]" 2>"$VENV/triangle-build.log"; then
        # Triangle has no wheel for every Python (none for Debian sid's 3.14 in
        # December 2026), and its 2020 sources need their C made again; it is optional.
        "$VENV/bin/python" -m pip install -q --no-build-isolation -e .
        echo "setup: the Triangle extra did not install (no wheel for this Python?); building Triangle from its sources"
        if ! triangle_from_source; then
            echo "setup: the optional Triangle backend did not install (log: $VENV/triangle-build.log);"
            echo "       the 2-D Delaunay uses Qhull instead (RemeshSettings.backend='auto')"
        fi
    fi
    echo "$want" > "$stamp"
fi
"$VENV/bin/python" -c "import pfem_dolfinx, dolfinx; print('setup: pfem-dolfinx', pfem_dolfinx.__version__, 'on dolfinx', dolfinx.__version__)"

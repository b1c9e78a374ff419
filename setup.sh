#!/usr/bin/env bash
# One-time (idempotent) set-up of a fresh Debian 12 machine:
#   1. libLLVM 19 for Dr.Jit's CPU backend (Debian's default LLVM 15 miscompiles
#      float min/max and aborts every render, see README.md "Set-up");
#   2. a virtual environment in .venv with the project and its test tools;
#   3. with --bench: Mesa's llvmpipe through EGL and moderngl, for `raster bench --compare-llvmpipe`;
#   4. with --browser: Chromium and playwright, for the test that opens validate's HTML report.
set -euo pipefail
cd "$(dirname "$0")"
BENCH=0; BROWSER=0
for arg in "$@"; do
    case "$arg" in
        --bench) BENCH=1 ;;
        --browser) BROWSER=1 ;;
        *) echo "setup: unknown option $arg (options: --bench, --browser)" >&2; exit 2 ;;
    esac
done
SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"

have_llvm19() { ldconfig -p 2>/dev/null | grep -q 'libLLVM.so.19\|libLLVM-19.so'; }

if ! have_llvm19; then
    echo "setup: installing libllvm19 (Dr.Jit's LLVM backend needs LLVM >= 19 here)"
    if ! { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libllvm19; } >/tmp/raster-apt.log 2>&1; then
        echo "setup: could not install libllvm19 (log: /tmp/raster-apt.log)." >&2
        echo "setup: install it by hand: 'apt-get install libllvm19' (Debian 12 package 1:19.1.7-3~deb12u1)," >&2
        echo "setup: or point DRJIT_LIBLLVM_PATH at an LLVM >= 19 libLLVM.so, then run this again." >&2
        exit 1
    fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PY" -m venv .venv
fi
if ! .venv/bin/python -c 'import raster, cli, drjit, mitsuba, OpenImageIO, trimesh, pytest, hypothesis, distributed' 2>/dev/null \
   || [ pyproject.toml -nt .venv/.installed ]; then
    echo "setup: installing the project into .venv"
    .venv/bin/pip install -q --disable-pip-version-check -e '.[test,distributed]'   # Dask: the tests start clusters
    touch .venv/.installed
fi

if [ "$BENCH" = 1 ]; then
    if ! ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so'; then
        echo "setup: installing Mesa's EGL/OpenGL (llvmpipe) for raster bench --compare-llvmpipe"
        if ! { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri; } \
                >/tmp/raster-apt-bench.log 2>&1; then
            echo "setup: could not install libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri (log: /tmp/raster-apt-bench.log)" >&2
            exit 1
        fi
    fi
    if ! .venv/bin/python -c 'import moderngl' 2>/dev/null; then
        echo "setup: installing moderngl into .venv"
        .venv/bin/pip install -q --disable-pip-version-check -e '.[test,distributed,bench]'
    fi
fi

if [ "$BROWSER" = 1 ]; then
    if ! command -v chromium >/dev/null 2>&1; then
        echo "setup: installing chromium for the report test (tests/test_report.py)"
        if ! { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq chromium; } >/tmp/raster-apt-browser.log 2>&1; then
            echo "setup: could not install chromium (log: /tmp/raster-apt-browser.log)" >&2
            exit 1
        fi
    fi
    if ! .venv/bin/python -c 'import playwright' 2>/dev/null; then
        echo "setup: installing playwright into .venv (it drives the system chromium)"
        .venv/bin/pip install -q --disable-pip-version-check -e '.[test,distributed,bench,browser]'
    fi
fi

# The project's own bytecode. pip compiles an installed package's modules, but not those of an
# editable install, so Python compiled raster's and cli's sources in every process where it may not
# write __pycache__ (PYTHONDONTWRITEBYTECODE, a read-only checkout): 0.1 s of a cold
# `raster render scenes/spot.toml` here (docs/performance.md, "Cold start"). A source edited later
# is compiled again from its newer timestamp, so this never runs stale code.
.venv/bin/python -m compileall -q raster cli bench references >/dev/null

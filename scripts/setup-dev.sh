#!/usr/bin/env bash
# Sets up everything the test suite needs on a fresh machine, from this repo's own files:
# a virtualenv in .venv with trulyppo and its test extras, the prometheus/promtool binaries
# in .venv/bin (a real Prometheus server for the scrape tests) and, on Debian, the EGL/Mesa
# packages MuJoCo renders with headless (the video test). Idempotent; safe to run again.
#
#   bash scripts/setup-dev.sh                        everything
#   bash scripts/setup-dev.sh --prometheus-only DIR  only the Prometheus binaries, into DIR
set -euo pipefail
cd "$(dirname "$0")/.."

# The Prometheus binaries (prometheus, promtool) for the scrape and alert-rule tests: taken from
# PATH if there, else Debian's package is downloaded and only its two binaries are unpacked into
# the target directory. Nothing is installed system-wide; no service is enabled, started,
# stopped or killed.
provide_prometheus() {
    local bin=$1 tmp deb
    mkdir -p "$bin"
    [ -x "$bin/prometheus" ] && [ -x "$bin/promtool" ] && return 0
    if command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1; then
        ln -sf "$(command -v prometheus)" "$bin/prometheus"
        ln -sf "$(command -v promtool)" "$bin/promtool"
    elif command -v apt-get >/dev/null 2>&1 && command -v dpkg-deb >/dev/null 2>&1; then
        echo "fetching Debian's prometheus package (binaries only, into $bin)"
        tmp=$(mktemp -d)
        if [ "$(id -u)" = 0 ]; then apt-get update -qq >/dev/null || true; fi
        (cd "$tmp" && apt-get download -qq prometheus >/dev/null 2>&1) || true
        deb=$(find "$tmp" -maxdepth 1 -name 'prometheus_*.deb' | head -1)
        if [ -n "$deb" ]; then
            dpkg-deb -x "$deb" "$tmp/x"
            install -m 755 "$tmp/x/usr/bin/prometheus" "$tmp/x/usr/bin/promtool" "$bin/"
        fi
        rm -rf "$tmp"
    fi
    if ! { [ -x "$bin/prometheus" ] && [ -x "$bin/promtool" ]; }; then
        echo "error: could not provide prometheus/promtool (needed by the scrape and" \
             "alert-rule tests); install Debian's 'prometheus' package or put both on PATH" >&2
        return 1
    fi
}

# Headless OpenGL for MuJoCo's off-screen rendering (trulyppo eval --video and its test): EGL
# with Mesa's software driver, from Debian's packages. Only the missing ones are installed (as
# root; otherwise the command to run is printed and the script fails, since the video test
# must not skip in CI).
GL_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0)
provide_headless_gl() {
    local missing=() p
    if ! command -v dpkg-query >/dev/null 2>&1; then
        echo "note: not a Debian system; headless rendering needs EGL with Mesa (${GL_PACKAGES[*]})"
        return 0
    fi
    for p in "${GL_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "installing Debian's ${missing[*]} (headless MuJoCo rendering)"
        apt-get update -qq >/dev/null || true
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            "${missing[@]}" >/dev/null
    else
        echo "error: headless rendering needs: sudo apt-get install -y ${missing[*]}" >&2
        return 1
    fi
}

if [ "${1:-}" = "--prometheus-only" ]; then
    provide_prometheus "${2:?usage: setup-dev.sh --prometheus-only DIR}"
    exit 0
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
# torch==2.13.0 (pyproject.toml) fixes the version, not the build: this machine's pip resolves it to
# a CPU wheel on local disk; elsewhere pass --index-url https://download.pytorch.org/whl/cpu first
# (the image does, deploy/compose/Dockerfile) or PyPI's multi-GB CUDA build is pulled
.venv/bin/pip install --quiet --disable-pip-version-check -e '.[test]'
provide_prometheus .venv/bin
provide_headless_gl
echo "setup done: $(.venv/bin/python --version), $(.venv/bin/trulyppo --version)"

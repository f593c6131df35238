#!/usr/bin/env bash
# Sets up everything the test suite needs on a fresh machine, from this repo's own files:
# a virtualenv in .venv with trulyppo and its test extras, and Debian's prometheus package
# (a real Prometheus server for the scrape tests). Idempotent; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
# torch is pinned to the CPU build in pyproject.toml (an unpinned torch pulls a CUDA build)
.venv/bin/pip install --quiet --disable-pip-version-check -e '.[test]'

if ! command -v prometheus >/dev/null 2>&1 || ! command -v promtool >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "installing Debian's prometheus package (for the scrape tests)"
        apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus >/dev/null
        # the package starts a system service; the tests run their own servers on loopback
        (systemctl stop prometheus prometheus-node-exporter 2>/dev/null || true)
        (pkill -x prometheus-node-exporter 2>/dev/null || true)
    else
        echo "warning: prometheus/promtool not found and cannot apt-get install; the" \
             "Prometheus scrape tests will fail. Install Debian's 'prometheus' package." >&2
    fi
fi
echo "setup done: $(.venv/bin/python --version), $(.venv/bin/trulyppo --version)"

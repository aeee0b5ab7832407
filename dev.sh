#!/usr/bin/env bash
# vispos developer entry point: sets everything up, then runs one job.
#
#   ./dev.sh run [ARGS...]    set up, then `vispos run ARGS` (no ARGS: the simulated thesis docking)
#   ./dev.sh test [ARGS...]   set up (Python venv + the independent decoders), then lint, the dependency
#                             check (deptry) and the test suite
#   ./dev.sh setup            set up only
#
# Needs Python 3.11+ (python3.11 or python3) and, for the tests, Node.js >= 18 with npm and
# gpsd and PostgreSQL (installed with the OS package manager when missing and we are root).
set -euo pipefail
cd "$(dirname "$0")"

VENV=${VISPOS_VENV:-.venv}

find_python() {
    for py in python3.11 python3.12 python3.13 python3; do
        if command -v "$py" >/dev/null 2>&1 &&
            "$py" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
            echo "$py"
            return 0
        fi
    done
    echo "dev.sh: need Python >= 3.11 (install python3.11 with your package manager)" >&2
    return 1
}

apt_install() {
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "dev.sh: installing $* with apt-get" >&2
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
    else
        echo "dev.sh: please install $* with your package manager" >&2
        return 1
    fi
}

setup_python() {
    local py
    py=$(find_python)
    if [ ! -x "$VENV/bin/python" ]; then
        "$py" -m venv "$VENV" 2>/dev/null || { apt_install python3-venv && "$py" -m venv "$VENV"; }
    fi
    # reinstall only when the project's metadata changed
    local stamp="$VENV/.vispos-installed-$(sha1sum pyproject.toml | cut -c1-12)"
    if [ ! -f "$stamp" ]; then
        "$VENV/bin/python" -m pip install -q --upgrade pip
        "$VENV/bin/python" -m pip install -q -e ".[test]"
        rm -f "$VENV"/.vispos-installed-*
        touch "$stamp"
    fi
}

setup_decoders() {
    # gpsd: the independent NMEA decoder (the tests run their own instances on their
    # own ports). Not fatal here: without it the gpsd tests fail and say why.
    if ! command -v gpsd >/dev/null 2>&1 && [ ! -x /usr/sbin/gpsd ]; then
        apt_install gpsd || echo "dev.sh: gpsd missing: the NMEA gpsd tests will fail" >&2
    fi
    # poppler (pdftoppm) and librsvg (rsvg-convert): independent rasterisers the marker-sheet
    # tests render `vispos markers` PDF/SVG output with
    if ! command -v pdftoppm >/dev/null 2>&1 || ! command -v rsvg-convert >/dev/null 2>&1; then
        apt_install poppler-utils librsvg2-bin || echo "dev.sh: pdftoppm/rsvg-convert missing: the marker sheet tests will fail" >&2
    fi
    # node-mavlink: the independent MAVLink decoder the tests check our bytes with
    if ! command -v npm >/dev/null 2>&1 || ! command -v node >/dev/null 2>&1; then
        apt_install nodejs npm
    fi
    local stamp="tests/decoders/node_modules/.vispos-$(sha1sum tests/decoders/package-lock.json | cut -c1-12)"
    if [ ! -f "$stamp" ]; then
        npm ci --prefix tests/decoders --no-audit --no-fund --loglevel=error
        touch "$stamp"
    fi
}

setup_postgres() {
    # PostgreSQL: the `vispos tune --storage postgresql://` scale-out test starts its own
    # throw-away server (initdb + pg_ctl on a free port). Not fatal here: without it that
    # test fails and says why.
    if ! command -v initdb >/dev/null 2>&1 && ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
        apt_install postgresql || echo "dev.sh: postgresql missing: the tune scale-out test will fail" >&2
    fi
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
    run)
        setup_python
        exec "$VENV/bin/vispos" run "$@"
        ;;
    test)
        setup_python
        setup_decoders
        setup_postgres
        "$VENV/bin/ruff" check vispos filters bridges tests bench tools
        # every import declared, every declared dependency used ([tool.deptry] in pyproject.toml);
        # the import layers are a test (tests/test_architecture.py)
        "$VENV/bin/deptry" .
        # the test files spread over every core (pytest-xdist); a file's tests stay together,
        # so its module fixtures are computed once
        exec "$VENV/bin/python" -m pytest -n auto --dist loadfile "$@"
        ;;
    setup)
        setup_python
        setup_decoders
        setup_postgres
        ;;
    *)
        sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'
        exit 2
        ;;
esac

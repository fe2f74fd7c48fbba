#!/usr/bin/env bash
# The README's quick start as one script: a virtual environment .venv/ in this checkout, the
# package installed into it, then `speechact demo` with any arguments given here.
#
#   bash scripts/quickstart.sh                       the demo on the bundled clip
#   bash scripts/quickstart.sh --seconds 10 --no-viewer
#   PYTHON=python3.12 bash scripts/quickstart.sh     another interpreter (default python3)
#
# A virtual environment works on every Python, including Debian's and Ubuntu's own (externally
# managed, PEP 668: pip refuses to install into it). Debian/Ubuntu need the python3-venv package
# for it; this script installs it with apt (through sudo unless root) when it is missing.
set -euo pipefail
case "${1:-}" in
  -h | --help)
    sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'
    exit 0
    ;;
esac
cd "$(dirname "$0")/.."
# shellcheck source=scripts/python_env.sh
. scripts/python_env.sh
make_venv "${PYTHON:-python3}" .venv
.venv/bin/pip install .
exec .venv/bin/speechact demo "$@"

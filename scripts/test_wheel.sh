#!/usr/bin/env bash
# Test what `pip install speechact` gives a user, not the checkout: build the wheel, install it
# into a fresh virtual environment, and run a set of tests against it (the bundled model, the
# viewer and robot descriptions are package data: these tests fail if the wheel lacks them).
# The checkout has no speechact/ folder, so `import speechact` in these tests is the wheel's.
#
#   bash scripts/test_wheel.sh            PYTHON=/usr/bin/python3 bash scripts/test_wheel.sh
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/python_env.sh
. scripts/python_env.sh

PYTHON="${PYTHON:-python3}"
WORK="$(mktemp -d -t speechact-wheel.XXXXXX)"
trap 'rm -rf "$WORK"' EXIT
TESTS=(
  tests/test_packaging.py::test_live_path_imports_no_torch
  tests/test_packaging.py::test_cli_lists_every_subcommand
  tests/test_packaging.py::test_checkout_does_not_shadow_the_installed_package
  tests/driver/test_generate_cli.py
  tests/driver/test_demo.py
  tests/driver/test_ws_sink.py
)

make_venv "$PYTHON" "$WORK/venv"
VPY="$WORK/venv/bin/python"
"$VPY" -m pip install -q --upgrade pip
echo "building the wheel" >&2
"$VPY" -m pip wheel -q --no-deps -w "$WORK/dist" .
WHEEL="$(ls "$WORK"/dist/speechact-*.whl)"
# [train]: the tests make tiny models with torch (the CPU build: constraints/test.txt).
"$VPY" -m pip install -q -c constraints/test.txt "$WHEEL[train]" pytest pytest-timeout
where="$("$VPY" -c 'import speechact; print(speechact.__file__)')"
case "$where" in
  "$WORK"/venv/*) echo "testing the installed wheel: $where" >&2 ;;
  *) echo "scripts/test_wheel.sh: speechact imports from $where, not from the wheel" >&2; exit 1 ;;
esac
# from a folder outside the checkout too: the command line works wherever the user is
(cd "$WORK" && "$VPY" -m speechact.driver.cli --help >/dev/null)
"$VPY" -m pytest -q -p no:cacheprovider "${TESTS[@]}"

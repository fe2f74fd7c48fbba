# Shared by scripts/quickstart.sh and scripts/test.sh (sourced, not run): find a Python that
# pip may install into. Debian's and Ubuntu's own python3 is "externally managed" (PEP 668: an
# EXTERNALLY-MANAGED file in its standard library folder), and pip refuses to install into it;
# a virtual environment made from it is not, and needs Debian's python3-venv package (Debian
# leaves ensurepip out of python3 itself).

# as_root CMD...: run CMD as root (directly, or through sudo).
as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi
}

# apt_install PKG...: install Debian packages that are missing.
apt_install() {
  local missing="" p
  for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
  [ -z "$missing" ] && return 0
  echo "installing Debian packages:$missing" >&2
  # shellcheck disable=SC2086  # one word per package
  as_root apt-get update -qq && as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
}

# is_externally_managed PY: true if pip refuses to install into PY's environment (PEP 668). The
# marker does not apply inside a virtual environment (sys.prefix != sys.base_prefix).
is_externally_managed() {
  "$1" -c '
import os, sys, sysconfig
marker = os.path.join(sysconfig.get_path("stdlib"), "EXTERNALLY-MANAGED")
sys.exit(0 if os.path.isfile(marker) and sys.prefix == sys.base_prefix else 1)
'
}

# make_venv PY DIR: make (or reuse) a virtual environment DIR from PY; on Debian/Ubuntu install
# python3-venv first when PY cannot make one. A DIR made by another Python version is remade.
make_venv() {
  local py="$1" dir="$2" want have
  want="$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
  if [ -x "$dir/bin/python" ]; then
    have="$("$dir/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null || true)"
    if [ "$have" = "$want" ] && "$dir/bin/python" -m pip --version >/dev/null 2>&1; then return 0; fi
    echo "$dir: made by another Python ($have, not $want) or broken: making it again" >&2
    rm -rf "$dir"
  fi
  if ! "$py" -c 'import ensurepip, venv' >/dev/null 2>&1; then
    if command -v dpkg >/dev/null 2>&1; then
      # python3-venv for the system's default python3, python3.X-venv for another version
      local pkg="python$want-venv"
      [ "$(/usr/bin/python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null)" = "$want" ] && pkg="python3-venv"
      apt_install "$pkg"
    else
      echo "$py cannot make a virtual environment (no ensurepip/venv module): install its venv support" >&2
      return 1
    fi
  fi
  echo "making a virtual environment in $dir (from $py, Python $want)" >&2
  "$py" -m venv "$dir"
}

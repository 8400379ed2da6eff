#!/usr/bin/env bash
# Create .venv in the checkout and install caml-seg into it (editable).
#   scripts/setup.sh        runtime only
#   scripts/setup.sh dev    plus the test and lint tools (pytest, ruff, notebook runner)
# Checks for the system GL libraries MuJoCo's headless (EGL) rendering needs and names the
# Debian packages when they are missing.
set -euo pipefail
cd "$(dirname "$0")/.."
extra=""
[ "${1:-}" = "dev" ] && extra="[dev]"

missing=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libEGL.so.1' || missing+=(libegl1)
have_lib 'libGL.so.1' || missing+=(libgl1)
ls /usr/share/glvnd/egl_vendor.d/*mesa*.json >/dev/null 2>&1 || missing+=(libegl-mesa0)
ls /usr/lib/*/dri/swrast_dri.so /usr/lib/*/dri/*_dri.so >/dev/null 2>&1 || missing+=(libgl1-mesa-dri)
if [ ${#missing[@]} -gt 0 ]; then
  echo "caml-seg setup: MuJoCo needs system GL libraries for headless rendering that are missing." >&2
  echo "  install them with:  sudo apt-get install -y ${missing[*]}" >&2
  exit 1
fi

python3 -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' || {
  echo "caml-seg setup: Python 3.10 or newer is needed (found $(python3 --version))" >&2; exit 1; }
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
# the filter hides setuptools' informational "Editable installation." block (nothing to act on)
PYTHONWARNINGS="ignore:Editable installation" .venv/bin/python -m pip install --quiet -e ".${extra}"
echo "caml-seg setup: ready (.venv/bin/caml-seg)" >&2

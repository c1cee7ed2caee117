#!/usr/bin/env bash
# Set up stereo-fisheye on a fresh Debian/Ubuntu machine: system packages, a virtual environment
# in .venv, and the package with its extras.  Idempotent: a second run only checks.
#
#   bash scripts/setup.sh          the tool (point clouds, Dask and numba included)
#   bash scripts/setup.sh --test   also the test set-up: torch + kornia pinned by
#                                  constraints-test.txt, pytest, headless Chromium for the
#                                  report test
set -euo pipefail
cd "$(dirname "$0")/.."

want_tests=0
[ "${1:-}" = "--test" ] && want_tests=1

sudo_cmd=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null 2>&1; then sudo_cmd="sudo"; fi

# system packages: libusb for open3d; chromium to check the HTML report in a real browser
pkgs="libusb-1.0-0"
[ "$want_tests" = 1 ] && pkgs="$pkgs chromium"
missing=""
for p in $pkgs; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  if command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing system packages:$missing" >&2
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq $missing >/dev/null
  else
    echo "setup: please install the system packages:$missing (no apt-get here)" >&2
  fi
fi

python=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$python" -m venv .venv
fi
pip=".venv/bin/python -m pip"
$pip install -q --upgrade pip >/dev/null 2>&1 || true
if [ "$want_tests" = 1 ]; then
  $pip install -q -c constraints-test.txt -e ".[all,test]"
else
  $pip install -q -e ".[pointcloud,dask,fast]"
fi
.venv/bin/python -c "import stereo_fisheye, cv2, numpy, scipy" >/dev/null
echo "setup: ready (.venv/bin/stereo-fisheye)" >&2

#!/usr/bin/env bash
# Set up vmnav on a fresh Debian/Ubuntu machine: system packages, then .venv/ with pinned deps.
#   system packages: libusb-1.0-0 (open3d loads it at import), libgomp1 (OpenMP runtime of open3d
#   and scikit-learn), python3-venv (to create .venv when the system Python lacks it), git.
set -euo pipefail
cd "$(dirname "$0")"

need=()
for pkg in libusb-1.0-0 libgomp1 git; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
PY=""
for cand in python3.11 python3.12 python3.13 python3; do
  if command -v "$cand" >/dev/null 2>&1 \
     && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    PY=$(command -v "$cand"); break
  fi
done
if [ -z "$PY" ]; then need+=(python3 python3-venv); fi
if [ -n "$PY" ] && ! "$PY" -c 'import venv, ensurepip' >/dev/null 2>&1; then need+=(python3-venv); fi
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "setup: installing system packages: ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
  [ -z "$PY" ] && PY=$(command -v python3)
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $PY"
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
echo "setup: installing vmnav and its pinned dependencies into .venv"
.venv/bin/python -m pip install -q -e ".[dev]"
.venv/bin/vmnav --version

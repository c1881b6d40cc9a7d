#!/usr/bin/env bash
# Idempotent set-up on a fresh Debian machine (run as root, or with sudo available):
#   system packages Open3D needs, a virtual environment at .venv/, the package installed editable.
#   --test also installs what the test-suite needs (pytest, the Khronos glTF validator, Blender as a module).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
WANT_TEST=0
[ "${1:-}" = "--test" ] && WANT_TEST=1

# --- system packages -------------------------------------------------------------------------
pkgs=(libusb-1.0-0 libvulkan1 mesa-vulkan-drivers xvfb libgl1 libegl1 libgomp1)
missing=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "[setup] installing system packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# --- virtual environment -----------------------------------------------------------------------
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  $PY -m venv .venv
fi
extras="cpu"
[ $WANT_TEST = 1 ] && extras="cpu,dev,mp4"
stamp=".venv/.o3dskin-$(sha1sum pyproject.toml | cut -c1-12)-$extras"
if [ ! -f "$stamp" ]; then
  echo "[setup] installing o3dskin[$extras] (editable)"
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q -e ".[$extras]"
  touch "$stamp"
fi
# byte-compile the package (an editable install does not, and PYTHONDONTWRITEBYTECODE stops Python from doing it
# at import time): each command would otherwise recompile ~12k lines at start-up (~0.1-0.2 s)
.venv/bin/python -m compileall -q o3dskin >/dev/null || true

if [ $WANT_TEST = 1 ]; then
  # Khronos glTF validator (npm), used by the export tests through a small Node script.
  if command -v npm >/dev/null 2>&1 && [ ! -d tools/gltf-validator/node_modules/gltf-validator ]; then
    echo "[setup] installing the Khronos glTF validator (npm)"
    (cd tools/gltf-validator && npm install --silent --no-audit --no-fund >/dev/null)
  fi
  # Blender as a Python module, in its own venv: GPL, a test-time consumer only, never a dependency.
  bstamp=".venv-blender/.ok-$(sha1sum tools/blender/requirements.txt 2>/dev/null | cut -c1-12)"
  if [ -f tools/blender/requirements.txt ] && [ ! -f "$bstamp" ]; then
    echo "[setup] installing Blender (bpy) into .venv-blender for the import test"
    $PY -m venv .venv-blender
    if .venv-blender/bin/python -m pip install -q -r tools/blender/requirements.txt; then
      touch "$bstamp"
    else
      echo "[setup] warning: bpy could not be installed; the Blender test will fail" >&2
    fi
  fi
fi
echo "[setup] ready: $ROOT/.venv/bin/o3dskin"

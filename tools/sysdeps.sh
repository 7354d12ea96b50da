#!/usr/bin/env bash
# Checks the system libraries that WeasyPrint (Pango, HarfBuzz and its font subsetter, fonts) and off-screen VTK
# (EGL with Mesa's drivers; OSMesa as the fallback) need, the PDF rasteriser the report
# tests use (poppler-utils), and what the fleet's tests run: a single-node Slurm (slurm-wlm, munge) and
# headless Chromium with its WebDriver (chromium, chromium-driver); installs the missing ones with apt-get
# (needs root).
set -euo pipefail
packages=(libpango-1.0-0 libpangoft2-1.0-0 libharfbuzz0b libharfbuzz-subset0 libfontconfig1 fonts-dejavu-core
          libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libxrender1 poppler-utils
          slurm-wlm munge chromium chromium-driver)
missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done
if [ ${#missing[@]} -eq 0 ]; then
  echo "sysdeps: all system libraries present"
  exit 0
fi
echo "sysdeps: installing ${missing[*]}"
if [ "$(id -u)" -ne 0 ]; then
  echo "sysdeps: not root; install these with: sudo apt-get install ${missing[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}"

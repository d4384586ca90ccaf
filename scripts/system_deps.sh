#!/usr/bin/env bash
# Debian packages LIBERO needs at import time (MuJoCo loads an OpenGL/EGL library even when
# nothing is rendered), and chromium, which the live-page test of the supervisor's REST API drives
# headless. Installs what is missing when run as root; otherwise says what to install.
set -euo pipefail
packages=(libegl1 libgl1 libglib2.0-0 chromium)
command -v dpkg >/dev/null || exit 0
missing=()
for p in "${packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ]; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
else
  echo "missing system packages: ${missing[*]} (sudo apt-get install ${missing[*]})" >&2
  exit 1
fi

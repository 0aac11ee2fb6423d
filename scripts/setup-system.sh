#!/usr/bin/env bash
# Install the Debian/Ubuntu libraries that the Python wheels load at run time:
# libusb for Open3D and pyrealsense2, GL/EGL for Open3D, OpenNI2 (with the -dev package for
# the unversioned libOpenNI2.so that the primesense bindings dlopen), and Chromium for the
# headless-browser test of the review report. Idempotent: does nothing when all are present.
set -euo pipefail
packages=(libusb-1.0-0 libgl1 libegl1 libgomp1 libopenni2-0 libopenni2-dev chromium)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "robolabel setup: missing system libraries (${missing[*]}) and no apt-get; install them with your package manager" >&2
  exit 1
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "robolabel setup: missing system libraries; run this once, then make setup again:" >&2
  echo "  sudo apt-get update && sudo apt-get install -y ${missing[*]}" >&2
  exit 1
fi
echo "robolabel setup: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null

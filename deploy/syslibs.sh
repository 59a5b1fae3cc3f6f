#!/bin/sh
# The system libraries Open3D's wheel links against even when no camera or window is used:
# - libusb-1.0 (for its RealSense support), everywhere;
# - on aarch64 (the Raspberry Pi) also libGL, libEGL, libX11 and libgfortran: that wheel is not the
#   x86-64 CPU-only build, it links its renderer and a BLAS/LAPACK built with gfortran (`import open3d`
#   fails without them; deploy/test-arm64.sh checks it on arm64).
# Install what is missing when we may; otherwise say exactly what to run.
set -eu
missing=""
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing="libusb-1.0-0"
if [ "$(uname -m)" = aarch64 ]; then
    ldconfig -p 2>/dev/null | grep -q 'libgfortran.so.5' || missing="$missing libgfortran5"
    ldconfig -p 2>/dev/null | grep -q 'libGL.so.1' || missing="$missing libgl1"
    ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || missing="$missing libegl1"
    ldconfig -p 2>/dev/null | grep -q 'libX11.so.6' || missing="$missing libx11-6"
fi
missing="${missing# }"
if [ -z "$missing" ]; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing $missing (needed by Open3D)"
    apt-get update -qq
    # shellcheck disable=SC2086  # one word per package
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing
else
    echo "Open3D needs $missing. Run:  sudo apt-get install -y $missing" >&2
    exit 1
fi

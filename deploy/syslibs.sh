#!/bin/sh
# Open3D's wheel links against libusb-1.0 (for its RealSense support) even when no camera is used.
# Install it when missing and we may; otherwise say exactly what to run.
set -eu
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing libusb-1.0-0 (needed by Open3D)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
else
    echo "Open3D needs libusb-1.0. Run:  sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
fi

#!/usr/bin/env bash
# Install (or upgrade) the edge station on Raspberry Pi OS / Debian 12.  Idempotent: running it again
# upgrades the package and re-installs the unit and udev rule, but never overwrites an edited config.
#
#   sudo deploy/install.sh [--prefix DIR] [--no-realsense] [--no-start]
#
# What it does: system packages; the `edge` system user in the gpio and plugdev groups; a venv in
# PREFIX/venv with this checkout and lgpio; pyrealsense2 (a wheel on x86_64, built from librealsense
# on a Pi); /etc/edge/edge.toml from the rig example if there is none; the udev rule; the systemd unit.
set -euo pipefail

PREFIX=/opt/edge
WITH_REALSENSE=1
START=1
LIBREALSENSE_VERSION=v2.55.1
SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

usage() {
    sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'
}

while [ $# -gt 0 ]; do
    case "$1" in
        --prefix)
            [ $# -ge 2 ] || { echo "install.sh: --prefix needs a directory" >&2; exit 2; }
            PREFIX="$2"; shift 2 ;;
        --no-realsense) WITH_REALSENSE=0; shift ;;
        --no-start) START=0; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done

if [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: run as root (sudo $0)" >&2
    exit 1
fi

say() { printf '==> %s\n' "$*"; }

VENV="$PREFIX/venv"
PY="$VENV/bin/python"
CONF_DIR=/etc/edge
CONF="$CONF_DIR/edge.toml"
STATE_DIR=/var/lib/edge

say "system packages"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq python3 python3-venv python3-dev libusb-1.0-0 udev mbpoll ca-certificates
# Open3D's aarch64 wheel is not the x86-64 CPU-only build: it links libGL, libEGL and libX11 (its
# renderer) and libgfortran (its bundled BLAS/LAPACK). Without them `import open3d` fails on the Pi
# (deploy/syslibs.sh says the same; deploy/test-arm64.sh checks it on arm64).
if [ "$(uname -m)" = aarch64 ]; then
    apt-get install -y -qq libgfortran5 libgl1 libegl1 libx11-6
fi

say "user edge (groups gpio, plugdev)"
for g in gpio plugdev; do
    getent group "$g" >/dev/null || groupadd --system "$g"
done
getent group edge >/dev/null || groupadd --system edge
if id edge >/dev/null 2>&1; then
    usermod -a -G gpio,plugdev edge
else
    useradd --system --gid edge --groups gpio,plugdev --home-dir "$STATE_DIR" --no-create-home \
        --shell /usr/sbin/nologin --comment "edge station" edge
fi

say "venv in $VENV"
install -d -m 0755 "$PREFIX"
[ -x "$PY" ] || python3 -m venv "$VENV"
"$PY" -m pip install -q --upgrade "pip>=23.1"
# A copy of the source beside the venv, so the docs the unit points to exist and upgrades are explicit.
install -d -m 0755 "$PREFIX/src"
if [ "$SRC" != "$PREFIX/src" ]; then
    cp -a "$SRC/." "$PREFIX/src/"
    rm -rf "$PREFIX/src/.venv" "$PREFIX/src/.git"
fi
"$PY" -m pip install -q --upgrade "$PREFIX/src"
# lgpio, the rig config's pin_factory ([gpio] pin_factory = "lgpio"), inside the venv: Raspberry Pi
# OS's python3-lgpio is the system Python's and a venv does not see it. PyPI's lgpio 0.0.0.2 is an
# empty placeholder, hence the floor. For CPython 3.11 on aarch64 PyPI has a 0.2.2.0 wheel
# (manylinux_2_34: Debian 12 and Raspberry Pi OS 12 have glibc 2.36), which `make test-arm64` installs
# (2026-12-22); for a Python it has no wheel for, the sdist builds with swig, and PYPI=1 links the lg
# library in statically (no liblgpio needed: plain Debian 12 has none).
if [ "$(uname -m)" = aarch64 ]; then
    apt-get install -y -qq swig build-essential
fi
PYPI=1 "$PY" -m pip install -q "$PREFIX/src[gpio]"
"$PY" -c 'import lgpio; lgpio.gpiochip_open' || {
    echo "install.sh: lgpio installed, but does not import (above)" >&2; exit 1; }
# A wheel that installs but cannot load a system library fails only here, not at pip time.
"$PY" -c 'import open3d, onnxruntime, cv2' || {
    echo "install.sh: the package installed, but open3d/onnxruntime/cv2 do not import (above)" >&2; exit 1; }
# Technicians type `edge ...`; it finds /etc/edge/edge.toml by itself.
ln -sf "$VENV/bin/edge" /usr/local/bin/edge

if [ "$WITH_REALSENSE" -eq 1 ]; then
    if "$PY" -c 'import pyrealsense2' 2>/dev/null; then
        say "pyrealsense2 already installed"
    elif [ "$(uname -m)" = x86_64 ]; then
        say "pyrealsense2 wheel"
        "$PY" -m pip install -q "$PREFIX/src[realsense]"
    else
        say "building librealsense $LIBREALSENSE_VERSION with Python bindings (about an hour on a Pi 4)"
        apt-get install -y -qq git cmake build-essential pkg-config libusb-1.0-0-dev libssl-dev
        BUILD="$(mktemp -d)"
        git clone --depth 1 --branch "$LIBREALSENSE_VERSION" https://github.com/IntelRealSense/librealsense.git \
            "$BUILD/librealsense"
        cmake -S "$BUILD/librealsense" -B "$BUILD/build" -DCMAKE_BUILD_TYPE=Release \
            -DBUILD_EXAMPLES=false -DBUILD_GRAPHICAL_EXAMPLES=false -DBUILD_PYTHON_BINDINGS=true \
            -DFORCE_RSUSB_BACKEND=true -DPYTHON_EXECUTABLE="$PY"
        cmake --build "$BUILD/build" -j "$(nproc)"
        cmake --install "$BUILD/build"
        # librealsense2.so went to /usr/local/lib with the install; the Python module goes into the venv.
        SITE="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["platlib"])')"
        find "$BUILD/build" -name 'pyrealsense2*.so*' -exec cp -P {} "$SITE/" \;
        ldconfig
        rm -rf "$BUILD"
        "$PY" -c 'import pyrealsense2' || { echo "install.sh: pyrealsense2 did not build" >&2; exit 1; }
    fi
fi

say "config $CONF"
install -d -m 0750 -o root -g edge "$CONF_DIR"
if [ -e "$CONF" ]; then
    echo "    keeping the existing $CONF"
else
    install -m 0640 -o root -g edge "$SRC/deploy/edge.rig.example.toml" "$CONF"
    echo "    installed the rig example: edit it for this station"
fi
install -d -m 0750 -o edge -g edge "$STATE_DIR"
"$VENV/bin/edge" config check "$CONF"

say "udev rule for the RealSense D435i"
install -m 0644 "$SRC/deploy/99-realsense.rules" /etc/udev/rules.d/99-realsense.rules
if command -v udevadm >/dev/null && [ -d /run/udev ]; then
    udevadm control --reload-rules
    udevadm trigger --subsystem-match=usb --attr-match=idVendor=8086
fi

say "systemd unit"
sed "s|/opt/edge/|$PREFIX/|g" "$SRC/deploy/edge.service" > /etc/systemd/system/edge.service
chmod 0644 /etc/systemd/system/edge.service
if [ -d /run/systemd/system ]; then
    systemd-analyze verify /etc/systemd/system/edge.service
    systemctl daemon-reload
    systemctl enable edge.service
    if [ "$START" -eq 1 ]; then
        if systemctl is-active --quiet edge.service; then
            systemctl restart edge.service
        else
            systemctl start edge.service
        fi
        systemctl --no-pager --lines=5 status edge.service || true
    fi
else
    echo "    systemd is not running here: unit installed, not started"
fi

say "done. Technicians who use the CLI join the group:  sudo usermod -a -G edge <user>"

#!/usr/bin/env bash
# Proof that the station installs and runs on the Raspberry Pi's architecture (issue 16), without a Pi:
# a Debian 12 (bookworm) arm64 root, built once with debootstrap and run under qemu-user emulation on
# an x86-64 host (natively on an arm64 one). In it deploy/install.sh installs the package from PyPI's
# aarch64 wheels, as on a Pi; then `edge --version`, `edge measure` and `edge detect` on simulated
# captures, a short `edge run --sim` and a subset of the tests run there, each step timed.
#
#   sudo deploy/test-arm64.sh [--root DIR] [--rebuild] [--x86-venv DIR] [--tests "PATH ..."]
#
#   --root DIR      the arm64 root (default .cache/arm64-root: built once, then reused)
#   --rebuild       delete the root and build it again, for an install from nothing
#   --x86-venv DIR  a venv on this host that measures the same captures, to compare (default .venv)
#   --tests "..."   the test files to run in the root (default: a few minutes' worth of pure ones)
#
# Needs root (debootstrap, chroot, mounts) and, on x86-64, qemu-user-static, debootstrap and
# binfmt-support, which it installs with apt-get when missing. Logs and results: .cache/arm64-out/.
# Prints a summary with the timings; exits non-zero if any step failed.

# The step_* functions and unmount_root are called by name (run_step, trap), which shellcheck cannot see.
# shellcheck disable=SC2317
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CACHE="$SRC/.cache"
ROOT="$CACHE/arm64-root"
OUT="$CACHE/arm64-out"
X86_VENV="$SRC/.venv"
REBUILD=0
SUITE=bookworm
MIRROR=http://deb.debian.org/debian
PREFIX=/opt/edge           # where install.sh puts the station, inside the root
RUN_BAGS=2
# Pure and fast: the PackML machine, the result type, the Sparkplug payload and edge-node machine,
# the detector (both graphs, decoding, config), the capture format and the pipeline's stages.
TESTS="tests/test_packml.py tests/test_results.py tests/fleet/test_payload.py tests/fleet/test_node.py
tests/vision/detector/test_roi.py tests/vision/detector/test_decode.py tests/vision/detector/test_config.py
tests/vision/test_capture.py tests/vision/test_stages.py"

usage() {
    sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
}

while [ $# -gt 0 ]; do
    case "$1" in
        --root)
            [ $# -ge 2 ] || { echo "test-arm64.sh: --root needs a directory" >&2; exit 2; }
            ROOT="$(realpath -m "$2")"; shift 2 ;;
        --rebuild) REBUILD=1; shift ;;
        --x86-venv)
            [ $# -ge 2 ] || { echo "test-arm64.sh: --x86-venv needs a directory" >&2; exit 2; }
            X86_VENV="$(realpath -m "$2")"; shift 2 ;;
        --tests)
            [ $# -ge 2 ] || { echo "test-arm64.sh: --tests needs test paths" >&2; exit 2; }
            TESTS="$2"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "test-arm64.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done

HOST_PKGS="qemu-user-static debootstrap binfmt-support"
if [ "$(id -u)" -ne 0 ]; then
    echo "test-arm64.sh: needs root (debootstrap, chroot, mounts). Run:  sudo make test-arm64" >&2
    echo "  (it installs, when missing:  sudo apt-get install -y $HOST_PKGS)" >&2
    exit 1
fi
case "$ROOT" in
    /|"") echo "test-arm64.sh: refusing root directory '$ROOT'" >&2; exit 2 ;;
esac

HOST_ARCH="$(uname -m)"
EMULATED=1
[ "$HOST_ARCH" = aarch64 ] && EMULATED=0

say() { printf '==> %s\n' "$*"; }

# --- the host: debootstrap, and qemu-aarch64 behind binfmt_misc -----------------------------------

host_tools() {
    local need=()
    command -v debootstrap >/dev/null || need+=(debootstrap)
    if [ "$EMULATED" -eq 1 ]; then
        [ -x /usr/bin/qemu-aarch64-static ] || need+=(qemu-user-static)
        command -v update-binfmts >/dev/null || need+=(binfmt-support)
    fi
    if [ ${#need[@]} -gt 0 ]; then
        if ! command -v apt-get >/dev/null; then
            echo "test-arm64.sh: install ${need[*]} (Debian: apt-get install -y ${need[*]})" >&2
            exit 1
        fi
        say "installing ${need[*]} on this host"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
    fi
    [ "$EMULATED" -eq 1 ] || return 0
    # The kernel hands aarch64 executables to qemu-aarch64-static through binfmt_misc. Without systemd
    # nothing mounts it or loads the handler qemu-user-static registered with binfmt-support.
    if [ ! -e /proc/sys/fs/binfmt_misc/register ]; then
        mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc
    fi
    if ! head -n1 /proc/sys/fs/binfmt_misc/qemu-aarch64 2>/dev/null | grep -qx enabled; then
        say "enabling the qemu-aarch64 binfmt handler"
        update-binfmts --enable qemu-aarch64 || true
    fi
    if ! head -n1 /proc/sys/fs/binfmt_misc/qemu-aarch64 2>/dev/null | grep -qx enabled; then
        echo "test-arm64.sh: no qemu-aarch64 binfmt handler. Run:  update-binfmts --enable qemu-aarch64" >&2
        exit 1
    fi
}

# --- mounts in the root, undone on exit --------------------------------------------------------------

MOUNTED=()
mount_in_root() {  # TYPE|bind SOURCE DIR [OPTIONS...]
    local type="$1" source="$2" dir="$3"
    shift 3
    mkdir -p "$dir"
    if ! mountpoint -q "$dir"; then
        if [ "$type" = bind ]; then
            mount --bind "$source" "$dir"
        else
            mount -t "$type" "$@" "$source" "$dir"
        fi
    fi
    MOUNTED=("$dir" "${MOUNTED[@]}")
}

unmount_root() {
    local dir
    for dir in "${MOUNTED[@]}"; do
        umount "$dir" 2>/dev/null || umount -l "$dir" 2>/dev/null || echo "test-arm64.sh: could not unmount $dir" >&2
    done
    MOUNTED=()
}
trap unmount_root EXIT

mounts_under() {
    awk -v root="$1/" 'index($2, root) == 1 { print $2 }' /proc/mounts
}

mount_root() {
    mount_in_root proc proc "$ROOT/proc"
    # No /sys under emulation: qemu-user shows the root this host's x86 /proc/cpuinfo, and ONNX Runtime's
    # cpuinfo, finding CPUs in /sys but no ARM ones there, crashes `import onnxruntime` (SIGSEGV).
    # Without /sys it warns ("cpuinfo_initialize failed") and runs. A Pi has both, and ARM ones.
    if [ "$EMULATED" -eq 0 ]; then
        mount_in_root sysfs sysfs "$ROOT/sys" -o ro
    fi
    mount_in_root devpts devpts "$ROOT/dev/pts" -o newinstance,ptmxmode=0666
    mount_in_root tmpfs tmpfs "$ROOT/dev/shm" -o mode=1777
    mkdir -p "$OUT" "$ROOT/root/arm64-out"
    mount_in_root bind "$OUT" "$ROOT/root/arm64-out"
    cp -L /etc/resolv.conf "$ROOT/etc/resolv.conf"
}

# Run a command in the root with a clean environment (none of the host's pip or Python settings).
in_root() {
    chroot "$ROOT" /usr/bin/env -i HOME=/root LANG=C.UTF-8 TERM=dumb COLUMNS=160 \
        PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_DEFAULT_TIMEOUT=120 \
        /bin/bash -euo pipefail -c "$1"
}

# --- steps: each runs in a subshell with its output in OUT/logs/STEP.log, and is timed ---------------

declare -A RESULT SECONDS_TAKEN
ORDER=()

note() {  # one line the summary prints beside the step
    printf '%s\n' "$*" >>"$OUT/notes/$STEP"
}

run_step() {  # NAME "NEEDS..." FUNCTION
    STEP="$1"
    local needs="$2" fn="$3" dep rc t0 t1
    ORDER+=("$STEP")
    rm -f "$OUT/notes/$STEP"
    for dep in $needs; do
        if [ "${RESULT[$dep]:-}" != ok ]; then
            RESULT[$STEP]=skipped
            SECONDS_TAKEN[$STEP]=0
            note "not run: $dep did not pass"
            say "$STEP: skipped ($dep did not pass)"
            return 0
        fi
    done
    say "$STEP"
    t0=$EPOCHREALTIME
    set +e
    ( set -e; "$fn" ) >"$OUT/logs/$STEP.log" 2>&1
    rc=$?
    set -e
    t1=$EPOCHREALTIME
    SECONDS_TAKEN[$STEP]="$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }')"
    if [ "$rc" -eq 0 ]; then
        RESULT[$STEP]=ok
        printf '    ok, %s s\n' "${SECONDS_TAKEN[$STEP]}"
    else
        RESULT[$STEP]=FAILED
        printf '    FAILED (exit %s) after %s s; the end of %s:\n' "$rc" "${SECONDS_TAKEN[$STEP]}" \
            "$OUT/logs/$STEP.log"
        tail -n 30 "$OUT/logs/$STEP.log" | sed 's/^/    | /'
    fi
    if [ -s "$OUT/notes/$STEP" ]; then
        sed 's/^/    /' "$OUT/notes/$STEP"
    fi
}

step_root() {
    if [ -e "$ROOT/.edge-arm64-root" ]; then
        note "cached: $ROOT (--rebuild builds it again)"
        return 0
    fi
    if [ -n "$(mounts_under "$ROOT")" ]; then
        echo "mounts under $ROOT; unmount them first:"; mounts_under "$ROOT"; return 1
    fi
    rm -rf "$ROOT"
    mkdir -p "$ROOT"
    if [ "$EMULATED" -eq 1 ]; then
        debootstrap --arch arm64 --foreign --variant=minbase "$SUITE" "$ROOT" "$MIRROR"
        # Debian registers qemu-aarch64 with the F flag (the kernel opens the interpreter once, so it
        # works in a chroot); without it the chroot needs its own copy.
        if ! grep -q '^flags:.*F' /proc/sys/fs/binfmt_misc/qemu-aarch64; then
            install -D -m 0755 /usr/bin/qemu-aarch64-static "$ROOT/usr/bin/qemu-aarch64-static"
        fi
        chroot "$ROOT" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin /debootstrap/debootstrap --second-stage
    else
        debootstrap --arch arm64 --variant=minbase "$SUITE" "$ROOT" "$MIRROR"
    fi
    cat >"$ROOT/etc/apt/sources.list" <<EOF
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb http://deb.debian.org/debian-security $SUITE-security main
EOF
    # Packages installed in the root start no services (udev, ...): invoke-rc.d asks policy-rc.d.
    printf '#!/bin/sh\nexit 101\n' >"$ROOT/usr/sbin/policy-rc.d"
    chmod 0755 "$ROOT/usr/sbin/policy-rc.d"
    echo "edge-arm64" >"$ROOT/etc/hostname"
    touch "$ROOT/.edge-arm64-root"
    note "built: $ROOT, Debian $(cat "$ROOT/etc/debian_version") arm64 ($(du -sh "$ROOT" | cut -f1))"
}

step_install() {
    # The checkout as git has it (tracked and untracked, not ignored: no .cache, no .venv), copied fresh.
    rm -rf "$ROOT/root/edge-src"
    mkdir -p "$ROOT/root/edge-src"
    if git -C "$SRC" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
        (cd "$SRC" && git ls-files -z --cached --others --exclude-standard |
            tar --null --ignore-failed-read -T - -cf -) | tar -xf - -C "$ROOT/root/edge-src"
    else
        tar -C "$SRC" --exclude=./.cache --exclude=./.venv --exclude=./.git -cf - . |
            tar -xf - -C "$ROOT/root/edge-src"
    fi
    # The root trusts what this host added to its CAs (a site's TLS-inspecting proxy, say), or pip could
    # not reach PyPI from behind it; ca-certificates picks them up when install.sh installs it.
    if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
        mkdir -p "$ROOT/usr/local/share/ca-certificates"
        cp /usr/local/share/ca-certificates/*.crt "$ROOT/usr/local/share/ca-certificates/"
        if [ -x "$ROOT/usr/sbin/update-ca-certificates" ]; then
            in_root "update-ca-certificates >/dev/null"
        fi
    fi
    # As on a Pi: no camera here, so no librealsense build; systemd does not run in a chroot.
    in_root "/root/edge-src/deploy/install.sh --no-realsense --no-start"
    in_root "$PREFIX/venv/bin/python -m pip list --format=freeze" >"$OUT/pip-freeze-arm64.txt"
    note "$(grep -iE '^(open3d|onnxruntime|numpy|opencv-python-headless|pymodbus|asyncua|cryptography|protobuf)==' \
        "$OUT/pip-freeze-arm64.txt" | tr '\n' ' ')"
    in_root "python3 /root/edge-src/deploy/arm64_checks.py built $PREFIX/venv" | tee -a "$OUT/notes/$STEP"
}

step_imports() {
    in_root "$PREFIX/venv/bin/python - <<'EOF'
import platform
import cv2, numpy, onnxruntime, open3d
from edge.vision.detector.infer import blocked_kernels_expected
print(f'{platform.machine()}, Python {platform.python_version()}, glibc {platform.libc_ver()[1]}')
print(f'numpy {numpy.__version__}, open3d {open3d.__version__}, onnxruntime {onnxruntime.__version__}, '
      f'opencv {cv2.__version__}; NCHWc kernels expected: {blocked_kernels_expected()}')
assert platform.machine() == 'aarch64', platform.machine()
assert not blocked_kernels_expected()
EOF" | tee "$OUT/notes/$STEP"
}

step_version() {
    in_root "edge --version" | tee "$OUT/notes/$STEP"
    grep -q "^edge $(sed -n 's/^version = "\(.*\)"/\1/p' "$SRC/pyproject.toml")$" "$OUT/notes/$STEP"
}

step_syslibs() {
    # After install.sh, the Makefile's check of the system libraries must find nothing missing.
    in_root "sh /root/edge-src/deploy/syslibs.sh"
    note "deploy/syslibs.sh: nothing missing"
}

step_captures() {
    in_root "set -x
        rm -rf /root/arm64-out/captures && mkdir -p /root/arm64-out/captures && cd /root/arm64-out/captures
        edge sim-scene --out bag-250x180x100 --length 250 --width 180 --height 100 --yaw 30 --seed 3
        edge sim-scene --out cut --cut --seed 2
        cp -r /root/edge-src/tests/fixtures/capture-320 capture-320"
    note "rendered bag-250x180x100 (seed 3) and cut (seed 2) in the root; capture-320 is the test fixture"
}

step_measure() {
    in_root "cd /root/arm64-out/captures && edge measure --json \$PWD/capture-320 \$PWD/bag-250x180x100 \$PWD/cut" \
        >"$OUT/measure-arm64.jsonl"
    in_root "python3 /root/edge-src/deploy/arm64_checks.py measure /root/arm64-out/measure-arm64.jsonl" |
        tee "$OUT/notes/$STEP"
}

step_detect() {
    # graph = "auto": the NCHWc graph on x86-64 only (docs/detector.md, "Two graphs of one model").
    in_root "edge detect --json /root/arm64-out/captures/bag-250x180x100" >"$OUT/detect-arm64.json"
    in_root "python3 /root/edge-src/deploy/arm64_checks.py detect /root/arm64-out/detect-arm64.json plain" |
        tee "$OUT/notes/$STEP"
}

step_run() {
    # Two free ports (the root shares this host's network), so a station already running here is no bother.
    in_root "ports=\$(python3 -c 'import socket
s = [socket.socket() for _ in range(2)]
for x in s: x.bind((\"127.0.0.1\", 0))
print(*(x.getsockname()[1] for x in s))')
        set -- \$ports
        echo \"ports: modbus \$1, opcua \$2\"
        rm -rf /tmp/edge-arm64-run
        edge run --sim --bags $RUN_BAGS --time-scale 0 --modbus-port \$1 --opcua-port \$2 \
            --state-dir /tmp/edge-arm64-run" >"$OUT/run-arm64.log" 2>&1 || {
        tail -n 40 "$OUT/run-arm64.log"; return 1; }
    in_root "python3 /root/edge-src/deploy/arm64_checks.py run /root/arm64-out/run-arm64.log $RUN_BAGS" |
        tee "$OUT/notes/$STEP"
}

step_devextra() {
    in_root "$PREFIX/venv/bin/python -m pip install -q '$PREFIX/src[dev]'"
    in_root "python3 /root/edge-src/deploy/arm64_checks.py built $PREFIX/venv" | tee "$OUT/notes/$STEP"
}

step_tests() {
    local tests
    tests="$(echo "$TESTS" | tr '\n' ' ')"
    in_root "cd $PREFIX/src && rm -rf .hypothesis && $PREFIX/venv/bin/python -m pytest -rs -p no:cacheprovider $tests" \
        | tee "$OUT/tests-arm64.log"
    note "$(echo "$tests" | wc -w) files: $(grep -E '(passed|failed|error)' "$OUT/tests-arm64.log" | tail -n1)"
}

step_x86() {
    # The same capture directories, measured by this host's venv running this checkout's code.
    local py="$X86_VENV/bin/python" cap
    export PYTHONPATH="$SRC"
    (cd "$OUT/captures" && "$py" -m edge measure --json "$PWD/capture-320" "$PWD/bag-250x180x100" "$PWD/cut") \
        >"$OUT/measure-x86.jsonl"
    # And the simulator: the same scenes rendered here, and measured here.
    rm -rf "$OUT/x86-captures"
    mkdir -p "$OUT/x86-captures"
    "$py" -m edge sim-scene --out "$OUT/x86-captures/bag-250x180x100" --length 250 --width 180 --height 100 \
        --yaw 30 --seed 3
    "$py" -m edge sim-scene --out "$OUT/x86-captures/cut" --cut --seed 2
    (cd "$OUT/x86-captures" && "$py" -m edge measure --json "$SRC/tests/fixtures/capture-320" \
        "$PWD/bag-250x180x100" "$PWD/cut") >"$OUT/measure-x86-render.jsonl"
    for cap in bag-250x180x100 cut; do
        if (cd "$OUT/captures/$cap" && sha256sum depth_*.png) | (cd "$OUT/x86-captures/$cap" && sha256sum -c --quiet -) \
            >/dev/null 2>&1; then
            note "$cap rendered on x86_64: the same depth PNGs, byte for byte"
        fi
    done
    "$py" "$SRC/deploy/arm64_checks.py" renders "$OUT/captures" "$OUT/x86-captures" | tee -a "$OUT/notes/$STEP"
    note "the captures rendered in the arm64 root, measured there and here:"
    in_root "python3 /root/edge-src/deploy/arm64_checks.py compare /root/arm64-out/measure-arm64.jsonl \
        /root/arm64-out/measure-x86.jsonl" | tee -a "$OUT/notes/$STEP"
    note "the same scenes rendered and measured here, against the arm64 render measured there:"
    in_root "python3 /root/edge-src/deploy/arm64_checks.py compare /root/arm64-out/measure-arm64.jsonl \
        /root/arm64-out/measure-x86-render.jsonl" | tee -a "$OUT/notes/$STEP"
}

# --- run --------------------------------------------------------------------------------------------

mkdir -p "$OUT/logs" "$OUT/notes"
host_tools
if [ "$REBUILD" -eq 1 ] && [ -e "$ROOT" ]; then
    if [ -n "$(mounts_under "$ROOT")" ]; then
        echo "test-arm64.sh: mounts under $ROOT, not deleting it:" >&2
        mounts_under "$ROOT" >&2
        exit 1
    fi
    say "deleting $ROOT (--rebuild)"
    rm -rf "$ROOT"
fi

T_START=$EPOCHREALTIME
run_step root "" step_root
[ "${RESULT[root]}" = ok ] && mount_root
run_step install "root" step_install
run_step imports "install" step_imports
run_step version "install" step_version
run_step syslibs "install" step_syslibs
run_step captures "install" step_captures
run_step measure "captures" step_measure
run_step detect "captures" step_detect
run_step run "install" step_run
run_step devextra "install" step_devextra
run_step tests "devextra" step_tests
if [ "$EMULATED" -eq 1 ] && [ -x "$X86_VENV/bin/python" ]; then
    run_step x86 "measure" step_x86
fi
TOTAL="$(awk -v a="$T_START" -v b="$EPOCHREALTIME" 'BEGIN { printf "%.1f", b - a }')"

{
    echo
    if [ "$EMULATED" -eq 1 ]; then
        echo "arm64 under emulation: Debian 12 arm64 in a chroot, qemu-user $(/usr/bin/qemu-aarch64-static --version | sed -n 's/.*version \([^ ]*\).*/\1/p') on $HOST_ARCH ($(nproc) cores): NOT Raspberry Pi timings"
    else
        echo "arm64, native: Debian 12 arm64 in a chroot on $HOST_ARCH ($(nproc) cores)"
    fi
    echo "host CPU: $(sed -n 's/^model name[[:space:]]*: //p' /proc/cpuinfo | head -n1)"
    printf '%-9s %-8s %8s  %s\n' step result seconds notes
    for s in "${ORDER[@]}"; do
        first=1
        if [ -s "$OUT/notes/$s" ]; then
            while IFS= read -r line; do
                if [ "$first" -eq 1 ]; then
                    printf '%-9s %-8s %8s  %s\n' "$s" "${RESULT[$s]}" "${SECONDS_TAKEN[$s]}" "$line"
                    first=0
                else
                    printf '%-9s %-8s %8s  %s\n' "" "" "" "$line"
                fi
            done <"$OUT/notes/$s"
        else
            printf '%-9s %-8s %8s\n' "$s" "${RESULT[$s]}" "${SECONDS_TAKEN[$s]}"
        fi
    done
    printf '%-9s %-8s %8s  logs in %s\n' total "" "$TOTAL" "$OUT/logs"
} | tee "$OUT/summary.txt"

for s in "${ORDER[@]}"; do
    [ "${RESULT[$s]}" = ok ] || exit 1
done
exit 0

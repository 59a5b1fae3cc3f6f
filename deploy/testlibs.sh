#!/bin/sh
# The fleet tests, the demo and the benchmarks run a real Mosquitto broker on free loopback ports
# (edge.fleet.mosquitto).  Install it when missing and we may; otherwise say exactly what to run and
# carry on: the broker tests then skip (unless EDGE_REQUIRE_MOSQUITTO=1, as in CI).
set -eu
if [ -x /usr/sbin/mosquitto ] || command -v mosquitto >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing mosquitto (the MQTT broker the fleet tests and the demo start)"
    # Debian's package enables and starts a system broker on port 1883.  We never use it (every
    # broker of ours is started on a free port), so keep it from starting: policy-rc.d exiting 101
    # tells invoke-rc.d "not now".  Docker images already have one; then it is left as it is.
    ours=""
    if [ ! -e /usr/sbin/policy-rc.d ]; then
        ours=/usr/sbin/policy-rc.d
        printf '#!/bin/sh\n# deploy/testlibs.sh: no services started while installing\nexit 101\n' >"$ours"
        chmod 755 "$ours"
        trap 'rm -f "$ours"' EXIT INT TERM
    fi
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends mosquitto
    if [ -n "$ours" ]; then
        rm -f "$ours"
        trap - EXIT INT TERM
    fi
else
    echo "The fleet tests and the demo need the Mosquitto MQTT broker. Run:  sudo apt-get install -y mosquitto" >&2
    echo "(until then the broker tests are skipped)" >&2
fi
exit 0

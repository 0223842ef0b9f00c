#!/bin/sh
# Create and bring up a virtual SocketCAN interface (default vcan0) for the HIL tests.
#
#   sudo tools/vcan_setup.sh [-q] [IFACE]
#
# Idempotent: an interface that already exists is only brought up; one that is up is left
# alone (no root needed then). When it cannot, it says exactly what is missing: the `ip`
# command, kernel CAN support, the vcan module, or root. On a kernel without CAN (AF_CAN
# unsupported) use the VM instead: python3 tools/vcan_vm.py -- COMMAND...
#
# Exit status: 0 when IFACE is up; 1 when something is missing (the message says what); 2 on
# bad arguments.
set -u

QUIET=0
IFACE=vcan0
usage() { echo "usage: $0 [-q] [IFACE]" >&2; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        -q|--quiet) QUIET=1 ;;
        -h|--help) usage ;;
        -*) echo "vcan_setup: error: unknown option $1" >&2; usage ;;
        *) IFACE="$1" ;;
    esac
    shift
done
case "$IFACE" in
    *[!A-Za-z0-9_.-]*|"") echo "vcan_setup: error: bad interface name '$IFACE'" >&2; exit 2 ;;
esac

say() { [ "$QUIET" = 1 ] || echo "vcan_setup: $*"; }
die() { echo "vcan_setup: error: $*" >&2; exit 1; }
VM_HINT="this machine cannot have a vcan; run the CAN tests in the VM instead:
  python3 tools/vcan_vm.py -- .venv/bin/python -m pytest tests/hil"

iface_exists() { ip link show dev "$IFACE" >/dev/null 2>&1; }
iface_up() { ip link show dev "$IFACE" 2>/dev/null | head -n1 | grep -q '[<,]UP[,>]'; }
is_root() { [ "$(id -u)" = 0 ]; }

# Why AF_CAN sockets cannot be opened ("" when they can), asked from Python when there is one.
af_can_error() {
    for py in python3 python; do
        if command -v "$py" >/dev/null 2>&1; then
            "$py" - <<'EOF' 2>/dev/null && return 0
import socket
try:
    socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
except (OSError, AttributeError) as exc:
    print(exc)
EOF
        fi
    done
    echo "unknown (no python3 to ask)"
}

module_available() {  # loaded, built in, or loadable by modprobe
    [ -d "/sys/module/$1" ] && return 0
    grep -qs "/$1.ko" "/lib/modules/$(uname -r)/modules.builtin" && return 0
    command -v modprobe >/dev/null 2>&1 && modprobe -n -q "$1" 2>/dev/null
}

command -v ip >/dev/null 2>&1 \
    || die "no 'ip' command (iproute2); install it: apt-get install -y iproute2"

if iface_up; then
    say "$IFACE is already up"
    exit 0
fi

if ! iface_exists; then
    # Kernel CAN support first: nothing else helps without it.
    if ! module_available can; then
        why="$(af_can_error)"
        if [ -n "$why" ]; then
            die "kernel $(uname -r) has no CAN support (AF_CAN socket: $why; no 'can' module in /lib/modules/$(uname -r)); $VM_HINT"
        fi
    fi
    if ! module_available vcan; then
        die "kernel $(uname -r) has CAN but no vcan module (CONFIG_CAN_VCAN); install the kernel's extra modules (Ubuntu: apt-get install linux-modules-extra-$(uname -r)), or $VM_HINT"
    fi
    is_root || die "creating $IFACE needs root: sudo $0 $IFACE"
    if [ ! -d /sys/module/vcan ]; then
        modprobe vcan || die "modprobe vcan failed"
    fi
    # "File exists" from a concurrent run is fine: the check below decides.
    ip link add dev "$IFACE" type vcan 2>/dev/null || iface_exists \
        || die "ip link add dev $IFACE type vcan failed: $(ip link add dev "$IFACE" type vcan 2>&1)"
    say "created $IFACE"
fi

is_root || die "bringing $IFACE up needs root: sudo $0 $IFACE"
ip link set up dev "$IFACE" || die "ip link set up dev $IFACE failed"
iface_up || die "$IFACE does not report UP after 'ip link set up'"
say "$IFACE is up"

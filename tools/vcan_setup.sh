#!/bin/sh
# Create and bring up a virtual CAN interface (default vcan0) on a Linux machine with SocketCAN.
# Idempotent: an existing interface is only brought up. POSIX sh, so it also runs under the
# busybox shell of the VM test initramfs.
#
#   sudo tools/vcan_setup.sh [IFACE]        # then: CAN_INTERFACE=socketcan CAN_CHANNEL=IFACE
set -eu

IFACE="${1:-vcan0}"

fail() {
    echo "vcan_setup: $*" >&2
    exit 1
}

[ "$(uname -s)" = Linux ] || fail "SocketCAN needs Linux; without it, try the daemon as rtcore run --sim-plant (drives in the same process: python-can's virtual interface joins buses within one process only)."
command -v ip >/dev/null 2>&1 || fail "'ip' not found: install iproute2 (or busybox ip)."

if ip link show "$IFACE" >/dev/null 2>&1; then
    # flags, not "state": a vcan reports state UNKNOWN even when up
    if ! ip link show "$IFACE" | grep -q -e '[<,]UP[,>]'; then
        [ "$(id -u)" -eq 0 ] || fail "$IFACE exists but is down; bring it up as root: sudo $0 $IFACE"
        ip link set up "$IFACE"
    fi
    echo "vcan_setup: $IFACE is up"
    exit 0
fi

[ "$(id -u)" -eq 0 ] || fail "creating $IFACE needs root (CAP_NET_ADMIN): sudo $0 $IFACE"

if [ ! -d /sys/module/vcan ]; then
    modprobe vcan 2>/dev/null || fail "cannot load kernel module 'vcan' for kernel $(uname -r). \
Debian's linux-image package ships it; on Ubuntu install linux-modules-extra-$(uname -r); \
containers need it loaded on the host. Without SocketCAN, rtcore run --sim-plant runs the drives in the same process (python-can's virtual interface joins buses within one process only, so it cannot reach a sim-plant in another)."
fi

ip link add dev "$IFACE" type vcan || fail "'ip link add dev $IFACE type vcan' failed."
ip link set up "$IFACE"
echo "vcan_setup: $IFACE created and up (CAN_INTERFACE=socketcan CAN_CHANNEL=$IFACE)"

#!/bin/busybox sh
# /init of the rtcore test VM (packed into the initramfs by tools/vm/run_in_vm.py).
#
# Runs as PID 1 under busybox sh. Everything per-run (which command, environment, extra
# shares, vcan interfaces) comes from the writable "results" 9p share that the host fills
# in before booting: vm.conf (sourced here) and job.sh (run inside the chroot).
#
# Console protocol (read by run_in_vm.py, hidden from the user):
#   @@RTCORE-VM-READY <uptime>@@   init is done, the command starts now
#   @@RTCORE-VM-DONE <status>@@    the command has exited
# The exit status is also written to /results/exit_status; fatal set-up errors to
# /results/vm_error (when the share could be mounted at all).

/bin/busybox mkdir -p /bin /sbin /usr/bin /usr/sbin /proc /sys /dev /host /results /tmp
/bin/busybox --install -s
export PATH=/bin:/sbin:/usr/bin:/usr/sbin

log() { echo "[vm-init] $*"; }

halt_vm() {
    sync
    poweroff -f
    # poweroff should not return; if it does, leaving PID 1 panics the kernel and
    # panic=-1 plus qemu -no-reboot end the VM.
    exit 1
}

fail() {
    log "FATAL: $*"
    [ -d /results ] && echo "$*" > /results/vm_error 2>/dev/null
    halt_vm
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

# Kernel modules, dependencies first (order computed from modules.dep on the host).
while read -r mod; do
    [ -n "$mod" ] || continue
    out=$(insmod "/lib/modules/$mod" 2>&1) || case "$out" in
        *"File exists"*) ;;
        *) fail "insmod $mod: $out" ;;
    esac
done < /modules.load

P9="trans=virtio,version=9p2000.L,msize=512000"

mount -t 9p -o "$P9" results /results || fail "cannot mount the results 9p share"
[ -r /results/vm.conf ] || fail "results share has no vm.conf"

# Host root, read-only. cache=loose lets the guest page cache keep what it has read (the
# host root does not change under a test run; -virtfs ...,multidevs=remap keeps inode
# numbers unique across the host's mount points so that this caching is safe).
mount -t 9p -o "$P9,ro,cache=loose" hostroot /host || fail "cannot mount the host root (9p)"

mount -t proc proc /host/proc || fail "mount /host/proc"
mount -t sysfs sysfs /host/sys || fail "mount /host/sys"
mount -t devtmpfs devtmpfs /host/dev || fail "mount /host/dev"
mkdir -p /host/dev/pts /host/dev/shm
mount -t devpts -o newinstance,ptmxmode=0666 devpts /host/dev/pts
mount -t tmpfs -o mode=1777 tmpfs /host/dev/shm
mount -t tmpfs -o mode=1777 tmpfs /host/tmp || fail "mount /host/tmp"
mount -t tmpfs -o mode=0755 tmpfs /host/run || fail "mount /host/run"
[ -d /host/var/tmp ] && mount -t tmpfs -o mode=1777 tmpfs /host/var/tmp
mkdir -p /host/run/rtcore-vm
mount -o bind /results /host/run/rtcore-vm || fail "bind the results share"

# Helpers for vm.conf.
rw_share() {  # rw_share TAG GUEST_PATH: a writable host directory at the same path
    mkdir -p "/host$2" 2>/dev/null  # needed when it lies under one of the tmpfs above
    mount -t 9p -o "$P9" "$1" "/host$2" || fail "cannot mount writable share $2"
}
tmpfs_at() {  # tmpfs_at GUEST_PATH: a scratch tmpfs over a directory
    mkdir -p "/host$1" 2>/dev/null
    mount -t tmpfs -o mode=1777 tmpfs "/host$1" || fail "cannot mount tmpfs on $1"
}
VM_VCAN=vcan0
VM_IP_TOOL=auto
. /results/vm.conf

ip link set lo up

# vcan interfaces: busybox ip first; the host's iproute2 (inside the chroot) as fallback.
for dev in $VM_VCAN; do
    if [ "$VM_IP_TOOL" != iproute2 ] && ip link add dev "$dev" type vcan 2>/dev/null; then
        how=busybox
    elif [ "$VM_IP_TOOL" != busybox ] \
            && PATH=/usr/sbin:/usr/bin:/sbin:/bin chroot /host ip link add dev "$dev" type vcan
    then
        how=iproute2
    else
        fail "cannot create $dev (ip tool: $VM_IP_TOOL)"
    fi
    ip link set up "$dev" || fail "cannot bring $dev up"
    log "$dev up (created with $how ip)"
done

read -r up _ < /proc/uptime
echo "@@RTCORE-VM-READY $up@@"
chroot /host /bin/sh /run/rtcore-vm/job.sh < /dev/null
status=$?
echo "$status" > /results/exit_status
echo "@@RTCORE-VM-DONE $status@@"
halt_vm

#!/bin/bash
# Guest init (PID 1) of bevhil's vcan harness inside user-mode Linux (UML).
#
# The harness (bevhil/vcan/runner.py) copies this file into a fresh job directory
# on the host, then boots `linux.uml rootfstype=hostfs init=$JOB/init.sh ...`: the
# guest's / is the host's /, so $JOB is readable and writable from both sides, and
# so is the rest of the host's file system (host /tmp is shared on purpose: no tmpfs
# is mounted over it).
#
# Job directory, written by the harness before boot, read here:
#   argv           the command, NUL-separated words
#   cwd            the working directory (no trailing newline)
#   env.sh         `export KEY='value'` lines: the whole environment of the command
#                  (plus BEVHIL_UML_MODULES, set here to the guest kernel's module tree)
#   interfaces     one vcan interface name a line
#   ids            "UID GID GROUPS..." of the caller; the command runs as UID
#   modules        the kernel's module tree (<dir>/<release>/kernel/...; no newline);
#                  absent: /usr/lib/uml/modules (Debian's user-mode-linux)
#   stdout.tty     present when the caller's stdout is a terminal: "ROWS COLS"
#   stderr.tty     the same for stderr
# Written here, read by the harness after power-off:
#   started        $EPOCHREALTIME when the command was started
#   status         the command's exit status (decimal)
#   init-error     one line, when the guest could not be set up (no status then)
#
# Consoles: the kernel console is host fd `con0` (a log file); guest /dev/tty1 and
# /dev/tty2 are the host-side pipes the harness relays to the caller's stdout and
# stderr. Both ttys are set raw, so bytes pass unchanged.

JOB=${0%/*}
PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export PATH

power_off() {
    sync
    echo o > /proc/sysrq-trigger
    # The power-off is asynchronous: PID 1 must not exit before it takes effect,
    # or the kernel panics ("Attempted to kill init") and UML aborts.
    while :; do sleep 1; done
}

fail() {
    printf '%s\n' "$*" > "$JOB/init-error"
    printf 'bevhil vcan-run guest init: %s\n' "$*" >&2
    power_off
}

mount_if_absent() {  # TYPE DIR [OPTIONS]
    # On hostfs an unmounted /proc or /sys is the host's directory, not a mount point.
    mountpoint -q "$2" && return 0
    mkdir -p "$2" && mount -t "$1" ${3:+-o "$3"} "$1" "$2" || fail "cannot mount $1 on $2"
}

# /proc first: power_off needs it.
mountpoint -q /proc || mount -t proc proc /proc || exit 1
mount_if_absent sysfs /sys
mount_if_absent devtmpfs /dev          # the kernel usually mounts it already
mount_if_absent devpts /dev/pts gid=5,mode=620,ptmxmode=666
mount_if_absent tmpfs /dev/shm mode=1777
# devtmpfs has no /dev/fd (udev makes it); bash's process substitution needs it.
[ -e /dev/fd ] || ln -s /proc/self/fd /dev/fd
for n in 0:stdin 1:stdout 2:stderr; do
    [ -e "/dev/${n#*:}" ] || ln -s "/proc/self/fd/${n%%:*}" "/dev/${n#*:}"
done

ip link set lo up || fail "cannot bring lo up"

# CAN core, raw and broadcast-manager sockets, the CAN device layer, then vcan.
modroot=/usr/lib/uml/modules
[ -f "$JOB/modules" ] && modroot=$(< "$JOB/modules")
release=$(uname -r)
moddir=$modroot/$release/kernel
[ -d "$moddir" ] || fail "kernel modules of the guest kernel $release: expected $moddir, but it is not a directory (set BEVHIL_UML_MODULES to the kernel's module tree)"
for mod in net/can/can.ko net/can/can-raw.ko net/can/can-bcm.ko \
           drivers/net/can/dev/can-dev.ko drivers/net/can/vcan.ko; do
    name=${mod##*/}; name=${name%.ko}; name=${name//-/_}
    [ -d "/sys/module/$name" ] && continue
    [ -f "$moddir/$mod" ] || fail "kernel module $moddir/$mod: expected a file, but it does not exist (is the user-mode-linux package complete?)"
    insmod "$moddir/$mod" || fail "insmod $moddir/$mod failed"
done

while IFS= read -r ifname; do
    [ -n "$ifname" ] || continue
    ip link add dev "$ifname" type vcan || fail "ip link add dev $ifname type vcan failed"
    ip link set "$ifname" up || fail "ip link set $ifname up failed"
done < "$JOB/interfaces"

for n in 1 2; do
    stty -F "/dev/tty$n" raw -echo || fail "stty raw on /dev/tty$n failed"
done
if [ -f "$JOB/stdout.tty" ]; then
    read -r rows cols < "$JOB/stdout.tty"
    stty -F /dev/tty1 rows "$rows" cols "$cols"
fi

# Where the caller's stream is a terminal, the command gets the guest tty itself;
# where it is a pipe or file, the command gets a pipe too (through cat), so that
# programs which look at isatty() behave as they would outside the guest.
relays=()
if [ -f "$JOB/stdout.tty" ]; then
    exec 3>/dev/tty1
else
    exec 3> >(exec cat > /dev/tty1); relays+=($!)
fi
if [ -f "$JOB/stderr.tty" ]; then
    exec 4>/dev/tty2
else
    exec 4> >(exec cat > /dev/tty2); relays+=($!)
fi

mapfile -d '' -t argv < "$JOB/argv"
[ ${#argv[@]} -gt 0 ] || fail "$JOB/argv: expected a command, but it is empty"
cwd=$(< "$JOB/cwd")
read -r uid gid groups < "$JOB/ids"
setpriv=$(command -v setpriv)

printf '%s\n' "$EPOCHREALTIME" > "$JOB/started"
(
    cd "$cwd" 2>&4 || { echo "vcan-run: guest cannot cd to $cwd" >&4; exit 125; }
    # The command gets exactly the caller's environment, not the kernel's.
    for var in $(compgen -e); do unset "$var"; done
    . "$JOB/env.sh"
    # The one variable added: where the running kernel's modules are (a tc qdisc, say).
    export BEVHIL_UML_MODULES="$modroot"
    if ! command -v -- "${argv[0]}" > /dev/null; then
        printf 'vcan-run: %s: command not found in the guest (PATH=%s)\n' "${argv[0]}" "$PATH" >&4
        exit 127
    fi
    if [ "$uid" != 0 ]; then
        exec "$setpriv" --reuid="$uid" --regid="$gid" --groups="${groups:-$gid}" -- \
            "${argv[@]}" </dev/null >&3 2>&4 3>&- 4>&-
    fi
    exec "${argv[@]}" </dev/null >&3 2>&4 3>&- 4>&-
)
status=$?

# Let the relays drain; give up after about 5 s (a daemon the command left behind
# may hold the pipe open for ever).
exec 3>&- 4>&-
for pid in "${relays[@]}"; do
    for _ in {1..50}; do
        state=Z
        [ -e "/proc/$pid/stat" ] && read -r _ _ state _ < "/proc/$pid/stat"
        [ "$state" = Z ] && break
        sleep 0.1
    done
    [ "$state" = Z ] && wait "$pid" 2>/dev/null
done

printf '%s\n' "$status" > "$JOB/status"
power_off

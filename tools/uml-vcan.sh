#!/usr/bin/env bash
# Run a command with a real SocketCAN interface vcan0 up, and exit with that command's exit code.
#
#   tools/uml-vcan.sh [options] -- CMD [ARG...]
#
# Where the running kernel has AF_CAN (a lab PC), CMD runs natively; vcan0 is created first if it
# is missing and we are allowed to (root / CAP_NET_ADMIN), otherwise we say so and run CMD anyway.
# Where the kernel has no AF_CAN (these CI machines), CMD runs inside user-mode-linux (UML) whose
# root file system is the host's own (hostfs), so the same python, venv and checkout are visible
# (see VCAN.md). The init script mounts /proc and /sys, insmods can, can-raw, can-bcm, can-dev,
# vcan (in that order), brings vcan0 up, restores the caller's working directory and environment,
# runs CMD, writes its exit code into a result file on hostfs and powers off. UML is pinned to one
# CPU with taskset and gets a unique umid/uml_dir, so several instances can run side by side.
#
# Options:
#   --timeout S     kill UML (or the native CMD) after S seconds; exit 124 (default 900, env
#                   UML_VCAN_TIMEOUT_S)
#   --cpu N         CPU to pin UML to (default: the last CPU; env UML_VCAN_CPU)
#   --mem SIZE      UML memory (default 1024M; env UML_VCAN_MEM)
#   --env KEY=VAL   also set KEY=VAL for CMD (repeatable)
#   --native        never use UML (fail with 126 when the kernel has no AF_CAN)
#   --uml           always use UML, even when AF_CAN is available natively
#   --kernel PATH   the linux.uml to boot (env UML_VCAN_KERNEL; default: the one installed by
#                   --install-kernel if present, else the system's linux.uml)
#   -q, --quiet     do not print the runner's own status lines
#   --systemd DIR   boot a real systemd as PID 1 inside UML instead (always UML; see below)
#
#   tools/uml-vcan.sh --systemd DIR [options] -- CMD [ARG...]
#       The init script does the same set-up (vcan0 up), then mounts tmpfs on /run, /var/lib,
#       /var/log and /var/cache (UML's own mounts: nothing a unit writes there reaches the host;
#       /tmp stays the host's, where a checkout may live), creates the users of DIR/*.sysusers.conf with systemd-sysusers into
#       UML-private copies of /etc/passwd and /etc/group, and execs /lib/systemd/systemd --system.
#       systemd loads units ONLY from DIR and from generated ones (SYSTEMD_UNIT_PATH): empty
#       sysinit.target, basic.target and shutdown.target (unless DIR has them) and uml-vcan.target,
#       the one it boots, which starts CMD as a service (stdout on the console). CMD ends the boot:
#       its exit code is written to the result file and systemctl poweroff -ff follows. DIR is
#       bind-mounted (read-write, on the host) at $UML_VCAN_DIR=/run/uml-vcan/dir for CMD and the
#       units; host paths under /tmp and /var are hidden inside, so put what the units need in DIR.
#       No journald unless DIR links the host's systemd-journald units (units log to /dev/null).
#
#   tools/uml-vcan.sh --install-kernel
#       Fetch a newer UML kernel (Debian suite UML_VCAN_DEBIAN_SUITE, default sid) and the glibc it
#       needs, with apt-get download and a private source list (the system's apt config is not
#       touched), into ${XDG_CACHE_HOME:-~/.cache}/rehab-hil/uml, patch its ELF interpreter with
#       patchelf, and boot it once. Needed on hosts whose CPU has AVX-512/AMX: the XSAVE area
#       there is larger than UML <= 6.12 (Debian bookworm/trixie) expects, and every UML process
#       dies at its first context switch with "ptrace set fp regs failed, errno = 14".
#
# Environment reaching CMD inside UML: PATH, PYTHONPATH, HOME, USER, LANG, LC_ALL, TERM, TZ,
# TMPDIR, VIRTUAL_ENV, every REHAB_* and PYTEST_* variable, then the --env values. Nothing else
# crosses into UML (VCAN.md: "Environment variables do not cross into UML").
#
# Exit codes: CMD's own; 124 timeout; 125 UML ended without a result (crash, no kernel); 126 no
# way to get SocketCAN here (--native without AF_CAN, or linux.uml missing); 2 usage error.
set -uo pipefail

timeout_s=${UML_VCAN_TIMEOUT_S:-900}
cpu=${UML_VCAN_CPU:-}
mem=${UML_VCAN_MEM:-1024M}
mode=auto
quiet=0
kernel=${UML_VCAN_KERNEL:-}
cache_dir=${XDG_CACHE_HOME:-${HOME:-/tmp}/.cache}/rehab-hil/uml
install_kernel=0
systemd_dir=
extra_env=()

say() { [ "$quiet" = 1 ] || echo "uml-vcan: $*" >&2; }
usage() { sed -n '2,54p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --timeout) timeout_s=${2:?--timeout needs seconds}; shift 2 ;;
    --cpu) cpu=${2:?--cpu needs a number}; shift 2 ;;
    --mem) mem=${2:?--mem needs a size}; shift 2 ;;
    --env)
      case "${2:-}" in
        [A-Za-z_]*=*) extra_env+=("$2") ;;
        *) echo "uml-vcan: --env needs KEY=VALUE, got '${2:-}'" >&2; exit 2 ;;
      esac
      shift 2 ;;
    --native) mode=native; shift ;;
    --uml) mode=uml; shift ;;
    --kernel) kernel=${2:?--kernel needs a path}; shift 2 ;;
    --install-kernel) install_kernel=1; shift ;;
    --systemd) systemd_dir=${2:?--systemd needs a directory of units}; mode=uml; shift 2 ;;
    -q|--quiet) quiet=1; shift ;;
    -h|--help) usage ;;
    --) shift; break ;;
    *) echo "uml-vcan: unknown option '$1' (the command goes after --)" >&2; usage ;;
  esac
done

install_uml_kernel() {
  local suite=${UML_VCAN_DEBIAN_SUITE:-sid} tmp rc
  command -v apt-get >/dev/null || { echo "uml-vcan: --install-kernel needs apt-get (Debian)" >&2; return 126; }
  if ! command -v patchelf >/dev/null; then
    if [ "$(id -u)" = 0 ]; then apt-get install -y -qq patchelf >/dev/null; fi
    command -v patchelf >/dev/null || { echo "uml-vcan: --install-kernel needs patchelf (apt-get install patchelf)" >&2; return 126; }
  fi
  tmp=$(mktemp -d "${TMPDIR:-/tmp}/uml-kernel.XXXXXX") || return 125
  mkdir -p "$tmp/lists/partial" "$tmp/cache/archives/partial"
  # The mirror is the one this machine's apt already uses (UML_VCAN_DEBIAN_MIRROR overrides it).
  local mirror=${UML_VCAN_DEBIAN_MIRROR:-}
  if [ -z "$mirror" ]; then
    mirror=$(awk '/^URIs:/ && $2 !~ /security/ {print $2; exit}' /etc/apt/sources.list.d/*.sources 2>/dev/null)
  fi
  if [ -z "$mirror" ]; then
    mirror=$(awk '$1 == "deb" && $2 !~ /security/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null)
  fi
  [ -n "$mirror" ] || { echo "uml-vcan: no Debian mirror found in the apt sources; set UML_VCAN_DEBIAN_MIRROR" >&2; rm -rf "$tmp"; return 125; }
  echo "deb $mirror $suite main" > "$tmp/sources.list"
  local O=(-o "Dir::Etc::SourceList=$tmp/sources.list" -o Dir::Etc::SourceParts=/dev/null
           -o "Dir::State::Lists=$tmp/lists" -o "Dir::Cache=$tmp/cache" -o APT::Sandbox::User=root)
  say "fetching user-mode-linux and libc6 from Debian $suite"
  ( cd "$tmp" && timeout 600 apt-get "${O[@]}" update -qq && timeout 600 apt-get "${O[@]}" download user-mode-linux libc6 ) \
    || { echo "uml-vcan: download from Debian $suite failed" >&2; rm -rf "$tmp"; return 125; }
  rm -rf "$cache_dir.new" && mkdir -p "$cache_dir.new"
  dpkg-deb -x "$tmp"/user-mode-linux_*.deb "$cache_dir.new/uml" && dpkg-deb -x "$tmp"/libc6_*.deb "$cache_dir.new/libc" || { rm -rf "$tmp"; return 125; }
  local libdir="$cache_dir.new/libc/usr/lib/x86_64-linux-gnu"
  cp "$cache_dir.new/uml/usr/bin/linux.uml" "$cache_dir.new/linux.uml"
  patchelf --set-interpreter "$cache_dir/libc/usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2" \
           --set-rpath "$cache_dir/libc/usr/lib/x86_64-linux-gnu" "$cache_dir.new/linux.uml" || { rm -rf "$tmp"; return 125; }
  [ -f "$libdir/ld-linux-x86-64.so.2" ] || { echo "uml-vcan: libc6 package has no loader" >&2; rm -rf "$tmp"; return 125; }
  rm -rf "$cache_dir" && mv "$cache_dir.new" "$cache_dir"
  rm -rf "$tmp"
  say "installed $("$cache_dir/linux.uml" --version 2>/dev/null | tail -n1) as $cache_dir/linux.uml; test boot:"
  UML_VCAN_KERNEL="$cache_dir/linux.uml" "$0" --uml --timeout 120 -- sh -c 'ip -br link show vcan0'
}
if [ "$install_kernel" = 1 ]; then install_uml_kernel; exit $?; fi
[ $# -gt 0 ] || { echo "uml-vcan: no command given" >&2; usage; }
case "$timeout_s" in ''|*[!0-9]*) echo "uml-vcan: --timeout must be whole seconds" >&2; exit 2 ;; esac
if [ -n "$systemd_dir" ]; then
  [ "$mode" = uml ] || { echo "uml-vcan: --systemd boots UML; it cannot be combined with --native" >&2; exit 2; }
  [ -d "$systemd_dir" ] || { echo "uml-vcan: --systemd $systemd_dir: no such directory" >&2; exit 2; }
  systemd_dir=$(cd "$systemd_dir" && pwd -P)
  [ -x /lib/systemd/systemd ] || { echo "uml-vcan: --systemd needs systemd installed (/lib/systemd/systemd)" >&2; exit 126; }
fi

have_af_can() {
  python3 - <<'EOF' 2>/dev/null
import socket, sys
try:
    socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
except OSError:
    sys.exit(1)
EOF
}

run_native() {
  if ! ip link show vcan0 >/dev/null 2>&1; then
    if ip link add dev vcan0 type vcan 2>/dev/null || { modprobe vcan 2>/dev/null && ip link add dev vcan0 type vcan 2>/dev/null; }; then
      say "created vcan0"
    else
      say "vcan0 does not exist and cannot be created here (needs root: ip link add dev vcan0 type vcan)"
    fi
  fi
  ip link set up vcan0 2>/dev/null || true
  say "AF_CAN available: running natively"
  local kv
  for kv in ${extra_env[@]+"${extra_env[@]}"}; do export "${kv?}"; done
  timeout --kill-after=10 "$timeout_s" "$@"
  local rc=$?
  [ $rc -eq 124 ] && say "timed out after ${timeout_s} s"
  return $rc
}

if [ "$mode" != uml ] && have_af_can; then
  run_native "$@"; exit $?
fi
if [ "$mode" = native ]; then
  echo "uml-vcan: this kernel has no AF_CAN (errno 97) and --native was given" >&2; exit 126
fi
if [ -n "$kernel" ]; then
  uml_bin=$kernel
elif [ -x "$cache_dir/linux.uml" ]; then
  uml_bin=$cache_dir/linux.uml
else
  uml_bin=$(command -v linux.uml || true)
fi
if [ -z "$uml_bin" ] || [ ! -x "$uml_bin" ]; then
  echo "uml-vcan: no AF_CAN in this kernel and no linux.uml (apt-get install user-mode-linux kmod can-utils iproute2)" >&2
  exit 126
fi
kver=$("$uml_bin" --version 2>/dev/null | tr -d '\r' | tail -n1)
moddir=
for base in "$(dirname "$(dirname "$uml_bin")")/lib/uml/modules" "$(dirname "$uml_bin")/uml/usr/lib/uml/modules" /usr/lib/uml/modules; do
  if [ -d "$base/$kver/kernel" ]; then moddir=$base/$kver/kernel; break; fi
done
if [ -z "$moddir" ] || [ ! -f "$moddir/drivers/net/can/vcan.ko" ]; then
  echo "uml-vcan: UML kernel modules not found under /usr/lib/uml/modules (package user-mode-linux)" >&2
  exit 126
fi
if [ -z "$cpu" ]; then
  cpu=$(( $(nproc) - 1 ))
fi

work=$(mktemp -d "${TMPDIR:-/tmp}/uml-vcan.XXXXXX") || exit 125
umid="rehab-hil-$$-$RANDOM"
result="$work/result"
init="$work/init.sh"
uml_pid=
cleanup() {
  if [ -n "$uml_pid" ] && kill -0 "$uml_pid" 2>/dev/null; then
    kill -KILL -- "-$uml_pid" 2>/dev/null || kill -KILL "$uml_pid" 2>/dev/null
  fi
  rm -rf "$work"
}
trap cleanup EXIT
trap 'say "interrupted"; exit 130' INT TERM

# --systemd: the rest of the init script (after vcan0 is up), plus the generated units and the
# script CMD runs in. Inside UML: $work is /run/uml-vcan/work, DIR is /run/uml-vcan/dir.
write_systemd_boot() {
  local units="$work/units" w=/run/uml-vcan/work t status
  mkdir -p "$units"
  for t in sysinit basic shutdown; do
    [ -e "$systemd_dir/$t.target" ] || printf '[Unit]\nDescription=%s (empty: uml-vcan boots only its own units)\n' "$t.target" > "$units/$t.target"
  done
  printf '[Unit]\nDescription=uml-vcan: the command\nWants=uml-vcan-cmd.service\n' > "$units/uml-vcan.target"
  cat > "$units/uml-vcan-cmd.service" <<EOF
[Unit]
Description=uml-vcan: the command given after --
DefaultDependencies=no

[Service]
Type=simple
ExecStart=/bin/bash $w/cmd.sh
StandardInput=null
StandardOutput=tty
StandardError=inherit
TTYPath=/dev/console
EOF
  {
    echo '#!/bin/bash'
    echo '# generated by tools/uml-vcan.sh --systemd: CMD under systemd, then power off'
    emit_cmd_env
    echo 'export UML_VCAN_DIR=/run/uml-vcan/dir'
    echo '[ -z "${TMPDIR:-}" ] || mkdir -p "$TMPDIR"'
    printf 'cd %q || { echo 125 > %s/result; sync; systemctl poweroff -ff; }\n' "$PWD" "$w"
    printf '%q ' "$@"; echo '</dev/null 2>&1'
    echo "echo \$? > $w/result"
    echo 'sync'
    echo 'systemctl poweroff -ff || poweroff -ff'
  } > "$work/cmd.sh"
  # the rest of the init script
  echo 'mount -t tmpfs -o mode=0755 tmpfs /run'
  echo 'mkdir -p /run/uml-vcan/work /run/uml-vcan/dir /run/uml-vcan/root/etc'
  printf 'mount --bind %q /run/uml-vcan/work\n' "$work"
  printf 'mount --bind %q /run/uml-vcan/dir\n' "$systemd_dir"
  # /tmp and /var/tmp stay the host's: the checkout, its venv and the caller's files may live there
  # (a CI clone under /tmp); a unit's PrivateTmp= makes its own directory below them.
  echo 'for d in /var/lib /var/log /var/cache; do mount -t tmpfs -o mode=0755 tmpfs $d; done'
  echo 'set -- /run/uml-vcan/dir/*.sysusers.conf'
  echo 'if [ -e "$1" ]; then'
  echo '  r=/run/uml-vcan/root'
  echo '  for f in passwd group shadow gshadow; do [ ! -e /etc/$f ] || cp -p /etc/$f $r/etc/$f; done'
  echo '  if ! systemd-sysusers --root=$r "$@"; then echo "uml-vcan(init): systemd-sysusers $* failed" >&2; echo 125 > /run/uml-vcan/work/result; poweroff -f; fi'
  echo '  for f in passwd group shadow gshadow; do [ ! -e $r/etc/$f ] || mount --bind $r/etc/$f /etc/$f; done'
  echo 'fi'
  if [ "$quiet" = 1 ]; then status=no; else status=yes; fi
  printf 'exec env SYSTEMD_UNIT_PATH=%s/units:/run/uml-vcan/dir /lib/systemd/systemd --system --unit=uml-vcan.target --log-target=console --log-level=notice --show-status=%s\n' "$w" "$status"
}

# CMD's environment and working directory (the caller's), as shell lines.
emit_cmd_env() {
  local name kv
  for name in PATH PYTHONPATH HOME USER LANG LC_ALL TERM TZ TMPDIR VIRTUAL_ENV; do
    if [ -n "${!name+set}" ]; then printf 'export %s=%q\n' "$name" "${!name}"; fi
  done
  while IFS='=' read -r name _; do
    case "$name" in REHAB_*|PYTEST_*) printf 'export %s=%q\n' "$name" "${!name}" ;; esac
  done < <(env)
  for kv in ${extra_env[@]+"${extra_env[@]}"}; do printf 'export %q\n' "$kv"; done
  echo 'export UML_VCAN_INSIDE=1'
}

{
  echo '#!/bin/sh'
  echo '# generated by tools/uml-vcan.sh; runs as PID 1 inside user-mode-linux'
  echo 'export PATH=/usr/sbin:/sbin:/usr/bin:/bin'
  echo 'mount -t proc proc /proc'
  echo 'mount -t sysfs sys /sys'
  echo 'mount -t devpts devpts /dev/pts 2>/dev/null'
  echo 'ip link set up lo 2>/dev/null'
  printf 'M=%q\n' "$moddir"
  echo 'for m in net/can/can.ko net/can/can-raw.ko net/can/can-bcm.ko drivers/net/can/dev/can-dev.ko drivers/net/can/vcan.ko; do'
  echo '  insmod "$M/$m" || echo "uml-vcan(init): insmod $m failed" >&2'
  echo 'done'
  echo 'if ! { ip link add dev vcan0 type vcan && ip link set up vcan0; }; then'
  printf '  echo 125 > %q; poweroff -f; fi\n' "$result"
  if [ -z "$systemd_dir" ]; then
    emit_cmd_env
    printf 'cd %q || { echo 125 > %q; poweroff -f; }\n' "$PWD" "$result"
    printf '%q ' "$@"; echo '</dev/null 2>&1'
    printf 'echo $? > %q\n' "$result"
    echo 'sync'
    echo 'poweroff -f'
  else
    write_systemd_boot "$@"
  fi
} > "$init"
chmod +x "$init"

say "no AF_CAN here: running inside user-mode-linux (umid $umid, CPU $cpu, timeout ${timeout_s} s)"
# setsid: UML forks helper processes; on a timeout we kill the whole process group.
# con0: console output -> our stdout; input from /dev/null (UML must not put our tty in raw mode).
setsid taskset -c "$cpu" "$uml_bin" mem="$mem" rootfstype=hostfs rw init="$init" quiet \
  umid="$umid" uml_dir="$work" con=null con0=null,fd:1 </dev/null \
  2> >(tee "$work/stderr" | grep -v -e 'epollctl add err' -e 'ubd' -e '^SELinux' -e 'find_iomem' >&2) &
uml_pid=$!
deadline=$(( $(date +%s) + timeout_s ))
while kill -0 "$uml_pid" 2>/dev/null; do
  if [ "$(date +%s)" -ge "$deadline" ]; then
    say "timed out after ${timeout_s} s: killing UML"
    kill -KILL -- "-$uml_pid" 2>/dev/null || kill -KILL "$uml_pid" 2>/dev/null
    wait "$uml_pid" 2>/dev/null
    exit 124
  fi
  sleep 0.2
done
wait "$uml_pid" 2>/dev/null
uml_pid=
if [ ! -s "$result" ]; then
  echo "uml-vcan: UML ($uml_bin) ended without writing a result (kernel crash or init failure)" >&2
  if grep -q 'ptrace set fp regs failed' "$work/stderr" 2>/dev/null; then
    echo "uml-vcan: this CPU's XSAVE area (AVX-512/AMX) is too large for this UML kernel ($kver)." >&2
    echo "uml-vcan: fix: tools/uml-vcan.sh --install-kernel   (fetches a newer UML from Debian sid)" >&2
  fi
  exit 125
fi
rc=$(tr -dc '0-9' < "$result")
exit "${rc:-125}"

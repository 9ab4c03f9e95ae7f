#!/usr/bin/env bash
# One-time (idempotent) set-up of a machine for rehab-hil:
#  - Debian packages: user-mode-linux + kmod + iproute2 + can-utils (SocketCAN tests on kernels
#    without AF_CAN), tmux (terminal check of the dashboard), systemd (systemd-analyze verify),
#    chromium + poppler-utils (the session report rendered and its PDF read back in the tests).
#  - a virtual environment in .venv with the locked dependencies (requirements/lock.txt) and the
#    project, editable.
# Re-running it is cheap: it installs only what is missing.
#
#   tools/setup.sh            the full test machine (root for apt; tools/test.sh calls this)
#   tools/setup.sh --python   only the virtual environment: no apt, no root (tools/demo.sh calls this)
set -euo pipefail
cd "$(dirname "$0")/.."
python_only=0
[ "${1:-}" = "--python" ] && python_only=1

need_apt=()
if [ $python_only = 0 ]; then
command -v linux.uml >/dev/null 2>&1 || need_apt+=(user-mode-linux)
command -v insmod >/dev/null 2>&1 || need_apt+=(kmod)
command -v ip >/dev/null 2>&1 || need_apt+=(iproute2)
command -v candump >/dev/null 2>&1 || need_apt+=(can-utils)
command -v tmux >/dev/null 2>&1 || need_apt+=(tmux)
command -v systemd-analyze >/dev/null 2>&1 || need_apt+=(systemd)
command -v patchelf >/dev/null 2>&1 || need_apt+=(patchelf)
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)        # renders the session report (test_report)
command -v pdftotext >/dev/null 2>&1 || need_apt+=(poppler-utils) # reads the report's PDF back (test_report)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing Debian packages: ${need_apt[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "setup: missing Debian packages (install them as root): ${need_apt[*]}" >&2
    echo "setup: continuing; the tests that need them will say so." >&2
  fi
fi

# Debian's UML kernels <= 6.12 cannot boot on CPUs with AVX-512/AMX ("ptrace set fp regs failed,
# errno = 14"). Where the kernel has no AF_CAN and the stock UML does not boot, fetch a newer one
# (Debian sid, into ~/.cache/rehab-hil/uml) once; tools/uml-vcan.sh prefers it.
if ! python3 -c 'import socket; socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()' 2>/dev/null; then
  if ! tools/uml-vcan.sh --quiet --uml --timeout 60 -- true >/dev/null 2>&1; then
    echo "setup: the UML kernel here does not boot; installing a newer one (tools/uml-vcan.sh --install-kernel)"
    tools/uml-vcan.sh --install-kernel || echo "setup: could not install a bootable UML kernel; the SocketCAN tests will fail" >&2
  fi
fi
fi  # python_only

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
# Everything comes from the lock (requirements/lock.txt, every package pinned with its hashes), so a
# fresh clone in a year installs what CI tested today. The project itself goes in editable, without
# build isolation (its build tools, setuptools and setuptools-scm, are in the lock too), and again
# whenever the lock, pyproject.toml or the commit changes (the version comes from git).
stamp=.venv/.rehab-hil-installed
want="$(cat requirements/lock.txt pyproject.toml | sha256sum | cut -c1-16) $(git rev-parse HEAD 2>/dev/null || echo no-git)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing the locked dependencies and rehab-hil into .venv"
  .venv/bin/python -m pip install -q --disable-pip-version-check --require-hashes --no-deps \
    -r requirements/lock.txt || exit 1
  .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e . || exit 1
  .venv/bin/python -m pip check --disable-pip-version-check >/dev/null || {
    .venv/bin/python -m pip check; echo "setup: the lock is inconsistent (tools/lock.sh refreshes it)" >&2; exit 1; }
  echo "$want" >"$stamp"
fi
echo "setup: ok ($(.venv/bin/python --version), $(.venv/bin/hil --version))"

#!/usr/bin/env bash
# The README's second command (CI runs it): set up (idempotent) and run the whole test suite, in three stages:
#   1. host: the in-process tests (none of the markers `multiprocess`, `realtime`, `socketcan`),
#      on pytest-xdist workers, one per core (REHAB_HIL_TEST_WORKERS overrides; 0 runs them in
#      this process);
#   2. processes: the tests that start processes (`multiprocess`) or judge a loop on the wall
#      clock (`realtime`), one at a time, so that no other test competes with their deadlines;
#   3. socketcan: the SocketCAN tests (marker `socketcan`) over a real vcan0: natively where the
#      kernel has AF_CAN, otherwise inside user-mode-linux via tools/uml-vcan.sh.
# Either stage collecting no test (pytest exit 5) is a failure, as is any failed test.
set -uo pipefail
cd "$(dirname "$0")/.."
# REHAB_HIL_PYTHON: run the suite with another interpreter's packages (tools/check-latest.sh);
# the default is the locked .venv that tools/setup.sh makes.
if [ -n "${REHAB_HIL_PYTHON:-}" ]; then
  PY=$REHAB_HIL_PYTHON
else
  tools/setup.sh || exit 1
  PY=.venv/bin/python
fi
status=0

run_stage() {  # name, command...
  local name=$1; shift
  echo "== test stage: $name =="
  "$@"
  local rc=$?
  if [ $rc -eq 5 ]; then
    echo "test stage '$name': pytest collected no tests (exit 5) - treated as a failure" >&2
    status=1
  elif [ $rc -ne 0 ]; then
    echo "test stage '$name': failed (exit $rc)" >&2
    status=1
  fi
}

workers=${REHAB_HIL_TEST_WORKERS:-auto}
run_stage host "$PY" -m pytest -m "not socketcan and not multiprocess and not realtime" -n "$workers" "$@"
run_stage processes "$PY" -m pytest -m "(multiprocess or realtime) and not socketcan" "$@"
run_stage socketcan tools/uml-vcan.sh -- "$PY" -m pytest -m socketcan -p no:cacheprovider "$@"
exit $status

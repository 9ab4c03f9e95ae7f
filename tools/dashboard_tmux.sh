#!/usr/bin/env bash
# Real-terminal check of the dashboard: `hil demo` and `hil dashboard` in a private tmux server,
# the dashboard in an 80x24 pane; the pane's text (tmux capture-pane -p) is written to OUT.
#
#   tools/dashboard_tmux.sh [OUT]          (default OUT: dashboard_tmux_80x24.txt)
#
# Environment: PYTHON (default .venv/bin/python, else python3), HIL_DEMO_ARGS (extra `hil demo`
# arguments), NO_COLOR (passed through), WAIT_S (how long to wait for live data, default 60),
# START=1 (default) presses `s` to start the exercise before the capture.
# Exit codes: 0 captured with live data; 1 the dashboard never showed live data (the capture and
# the demo's log are still written: OUT and OUT.demo.log); 2 tmux missing.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-dashboard_tmux_80x24.txt}
if [ -x .venv/bin/python ]; then PY_DEFAULT=.venv/bin/python; else PY_DEFAULT=python3; fi
PY=${PYTHON:-$PY_DEFAULT}
WAIT_S=${WAIT_S:-60}
START=${START:-1}
command -v tmux >/dev/null 2>&1 || { echo "dashboard_tmux: tmux is not installed" >&2; exit 2; }

work=$(mktemp -d /tmp/hil-dash-tmux.XXXXXX)
sock="$work/control.sock"
srv="hil-dash-$$"
tm() { tmux -L "$srv" -f /dev/null "$@"; }
cleanup() {
  tm send-keys -t dash q 2>/dev/null
  sleep 0.5
  tm kill-server 2>/dev/null
  rm -rf "$work"
}
trap cleanup EXIT

nc_env=""
[ -n "${NO_COLOR+x}" ] && nc_env="NO_COLOR=1 "
# The demo in its own detached session (its output to a log), the dashboard in an 80x24 one.
tm new-session -d -s demo -x 120 -y 40 \
  "exec $PY -m hil.cli demo --socket '$sock' --duration ${DEMO_DURATION_S:-600} ${HIL_DEMO_ARGS:-} >'$work/demo.log' 2>&1"
tm set-option -g status off
tm new-session -d -s dash -x 80 -y 24 \
  "sleep 0.5; ${nc_env}TERM=xterm-256color exec $PY -m hil.cli dashboard --socket '$sock'"
tm set-option -t dash status off
tm resize-window -t dash -x 80 -y 24 2>/dev/null

capture() { tm capture-pane -p -t dash > "$OUT"; }
live() { grep -q "LINK OK" "$OUT" && grep -q "arm weight" "$OUT" && grep -Eq "angle [+-][0-9]" "$OUT"; }

deadline=$(( $(date +%s) + WAIT_S ))
ok=1
while [ "$(date +%s)" -lt "$deadline" ]; do
  capture
  if live; then ok=0; break; fi
  sleep 0.5
done
if [ $ok -eq 0 ] && [ "$START" = 1 ]; then
  tm send-keys -t dash s
  sleep 4
  capture
  live || ok=1
fi
size=$(tm display-message -p -t dash '#{pane_width}x#{pane_height}')
cp "$work/demo.log" "$OUT.demo.log" 2>/dev/null
echo "dashboard_tmux: pane $size, capture in $OUT ($( [ $ok -eq 0 ] && echo live || echo NOT live ))"
exit $ok

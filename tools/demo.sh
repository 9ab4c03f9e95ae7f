#!/usr/bin/env bash
# The README's first command: set up (idempotent) and run the main job on the embedded default: the
# simulated EPOS4 drive and the service as separate processes over udp_multicast, a 10 s passive
# exercise with online estimation and gravity support. Extra arguments go to `hil demo`.
# It needs Python 3.11 and nothing else: no apt, no root (the test machine's Debian packages come
# with tools/setup.sh, which tools/test.sh runs).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh --python
exec .venv/bin/hil demo "$@"

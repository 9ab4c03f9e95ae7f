#!/usr/bin/env bash
# Refresh the lock: resolve every dependency of pyproject.toml (the runtime, every extra, the test,
# lint and docs tools) to exact versions with their hashes, for every platform and Python >= 3.11,
# into requirements/lock.txt. Run it after changing a dependency in pyproject.toml, then run
# tools/test.sh and commit both files together.
#
#   tools/lock.sh             # re-resolve what pyproject.toml now asks; keep every pin it allows
#   tools/lock.sh --upgrade   # move every package to its newest release that fits
#
# Why a hashed requirements file (uv pip compile) and not uv.lock: pip installs it as it is
# (`pip install --require-hashes -r requirements/lock.txt`), so the lab PC and CI need nothing but
# Python's own pip; uv is needed only here, to resolve, at the version pinned below.
set -euo pipefail
cd "$(dirname "$0")/.."
UV_VERSION=0.13.15
tooldir=${XDG_CACHE_HOME:-$HOME/.cache}/rehab-hil/uv-$UV_VERSION
if [ ! -x "$tooldir/bin/uv" ]; then
  python3 -m venv "$tooldir"
  "$tooldir/bin/python" -m pip install -q --disable-pip-version-check "uv==$UV_VERSION"
fi
"$tooldir/bin/uv" pip compile pyproject.toml --extra test --extra docs --universal --python-version 3.11 \
  --generate-hashes --quiet ${1:+"$1"} -o requirements/lock.txt
echo "lock: $(grep -cE '^[a-z0-9]' requirements/lock.txt) packages pinned in requirements/lock.txt"

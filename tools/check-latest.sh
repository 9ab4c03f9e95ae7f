#!/usr/bin/env bash
# Would tomorrow's releases break us? Install the NEWEST release of every dependency that
# pyproject.toml allows (ignoring the lock and the exact pins of the lint and type tools) into a
# scratch venv, run the whole suite with it, and print what changed against the lock and what broke.
# It changes nothing in the tree; to adopt the new versions run `tools/lock.sh --upgrade`, fix what
# broke, and commit the lock with the fixes.
#
#   tools/check-latest.sh [pytest args...]     e.g. tools/check-latest.sh -x
#   tools/check-latest.sh --versions-only      only what the newest releases would change (no suite)
# Exit code: the suite's (0 = the newest releases pass).
set -uo pipefail
cd "$(dirname "$0")/.."
versions_only=0
if [ "${1:-}" = "--versions-only" ]; then versions_only=1; shift; fi
venv=${REHAB_HIL_LATEST_VENV:-.venv-latest}
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip setuptools setuptools-scm
# The exact pins are lifted: the newest ruff/mypy/import-linter/pytest are what we want to know about.
sed -E 's/"(ruff|mypy|import-linter)==[^"]*"/"\1"/' pyproject.toml >"$venv/pyproject.unpinned.toml"
deps=$("$venv/bin/python" - "$venv/pyproject.unpinned.toml" <<'PY'
import sys, tomllib
doc = tomllib.load(open(sys.argv[1], "rb"))["project"]
reqs = list(doc["dependencies"])
for extra, items in doc["optional-dependencies"].items():
    reqs += [r for r in items if not r.startswith("rehab-hil[")]
print("\n".join(reqs))
PY
)
echo "check-latest: installing the newest releases of $(echo "$deps" | wc -l) requirements"
echo "$deps" | "$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade -r /dev/stdin || exit 1
"$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e . || exit 1

echo "== versions that differ from requirements/lock.txt =="
"$venv/bin/python" - <<'PY'
import re
from importlib import metadata
lock = {}
for line in open("requirements/lock.txt"):
    m = re.match(r"^([A-Za-z0-9_.-]+)==([^ ;\\]+)", line)
    if m:
        lock.setdefault(m.group(1).lower().replace("_", "-"), set()).add(m.group(2))
changed = 0
for dist in sorted(metadata.distributions(), key=lambda d: d.metadata["Name"].lower()):
    name = dist.metadata["Name"].lower().replace("_", "-")
    if name in lock and dist.version not in lock[name]:
        print(f"  {name}: lock {'/'.join(sorted(lock[name]))} -> newest {dist.version}")
        changed += 1
print(f"  ({changed} packages differ)" if changed else "  (none: the lock is current)")
PY

[ $versions_only = 1 ] && exit 0
echo "== the suite on the newest releases =="
report=$(mktemp)
REHAB_HIL_PYTHON="$venv/bin/python" bash tools/test.sh -p no:cacheprovider "$@" 2>&1 | tee "$report"
rc=${PIPESTATUS[0]}
echo "== check-latest summary =="
grep -E "^(FAILED|ERROR) " "$report" | sed 's/^/  /' | sort -u || true
grep -E "^test stage .*(failed|no tests)" "$report" | sed 's/^/  /' || true
[ "$rc" = 0 ] && echo "  the newest releases pass the whole suite" || echo "  the newest releases break the suite (exit $rc)"
rm -f "$report"
exit "$rc"

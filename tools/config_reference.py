#!/usr/bin/env python3
"""Write docs/config-reference.md from the typed config models (hil/config/typed.py).

    python tools/config_reference.py           # (re)write the reference
    python tools/config_reference.py --check   # exit 1 if the file is out of date

tests/test_config.py fails when the committed reference differs from what this writes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.config.typed import config_reference_markdown  # noqa: E402 - after the path set-up

REFERENCE = ROOT / "docs" / "config-reference.md"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check that the file is up to date")
    args = ap.parse_args(argv)
    text = config_reference_markdown()
    if args.check:
        if not REFERENCE.exists() or REFERENCE.read_text(encoding="utf-8") != text:
            print(f"{REFERENCE} is out of date: run python tools/config_reference.py", file=sys.stderr)
            return 1
        return 0
    REFERENCE.write_text(text, encoding="utf-8")
    print(f"wrote {REFERENCE}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

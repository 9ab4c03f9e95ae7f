#!/usr/bin/env python3
"""The clinician's message catalogue: extract its texts, compile the ``.po`` files, check both.

The texts are every literal passed to ``hil.i18n._`` (or marked with ``N_``) in :data:`SOURCES`, and the string values
of the constants in :data:`CONSTANTS` (tables of texts that are translated where they are shown).

    python tools/compile_catalogue.py            # hil/locale/*/LC_MESSAGES/rehab-hil.po -> .mo
    python tools/compile_catalogue.py --check    # exit 1: a text without a translation, a .po
                                                 # entry no code uses, or a .mo that is not the .po's
    python tools/compile_catalogue.py --missing de   # the untranslated texts, as .po entries

The ``.mo`` writer is the format GNU gettext and the stdlib's :mod:`gettext` read (magic,
revision 0, the sorted original and translated tables, no hash table): what CPython's
``Tools/i18n/msgfmt.py`` writes, so no external tool is needed to build the package.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import struct
import sys
from collections.abc import Iterable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LOCALE = REPO / "hil" / "locale"
DOMAIN = "rehab-hil"

SOURCES = (
    "hil/clinical.py",
    "hil/dashboard/app.py",
    "hil/dashboard/widgets.py",
    "hil/service/report.py",
)
#: (module, name) or (module, name, msgctxt): the constant's texts, in that context if given.
CONSTANTS: tuple[tuple[str, ...], ...] = (
    ("hil.dashboard.widgets", "STATE_MEANING"),
    ("hil.dashboard.widgets", "ARM_WEIGHT_LABEL"),
    ("hil.dashboard.widgets", "INERTIA_LABEL"),
    ("hil.dashboard.app", "SERVICE_HINT"),
    ("hil.dashboard.app", "KEYS_SHOWN", "key"),
    ("hil.dashboard.app", "VIEW_NAMES", "key"),
    ("hil.clinical", "EXERCISE_KINDS"),
    ("hil.clinical", "ESTIMATE_PHASES"),
    ("hil.clinical", "TECHNICAL"),
)


def extract() -> list[str]:
    """Every clinician text, in first-seen order."""
    seen: dict[str, None] = {}
    for rel in SOURCES:
        tree = ast.parse((REPO / rel).read_text(encoding="utf-8"), rel)
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("_", "N_")
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)
            ):
                seen.setdefault(node.args[0].value, None)
    sys.path.insert(0, str(REPO))
    for module, name, *ctx in CONSTANTS:
        prefix = f"{ctx[0]}\x04" if ctx else ""  # gettext's context separator
        value = getattr(importlib.import_module(module), name)
        if isinstance(value, dict):
            texts = list(value.values())
        elif isinstance(value, tuple):  # (key, label) pairs: the labels
            texts = [v[1] if isinstance(v, tuple) else v for v in value]
        else:
            texts = [value]
        for text in texts:
            if text:
                seen.setdefault(prefix + text, None)
    return list(seen)


def _unquote(s: str) -> str:
    return ast.literal_eval(s)


def parse_po(path: Path) -> dict[str, str]:
    """msgid -> msgstr of a ``.po`` file (the header's empty msgid included; fuzzy entries
    skipped, as msgfmt does)."""
    out: dict[str, str] = {}
    msgid: list[str] | None = None
    msgstr: list[str] | None = None
    msgctxt: list[str] | None = None
    fuzzy = False
    cur: list[str] | None = None

    def flush() -> None:
        nonlocal msgid, msgstr, msgctxt, fuzzy
        if msgid is not None and msgstr is not None and not fuzzy:
            ctx = "".join(msgctxt) + "\x04" if msgctxt is not None else ""
            out[ctx + "".join(msgid)] = "".join(msgstr)
        msgid, msgstr, msgctxt, fuzzy = None, None, None, False

    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if line.startswith("#,") and "fuzzy" in line:
            flush()
            fuzzy = True
        elif line.startswith("#") or not line:
            if msgstr is not None:
                flush()
        elif line.startswith("msgctxt "):
            if msgstr is not None:
                keep = fuzzy
                flush()
                fuzzy = keep
            msgctxt = [_unquote(line[8:])]
            cur = msgctxt
        elif line.startswith("msgid "):
            if msgstr is not None and msgctxt is None:
                keep = fuzzy
                flush()
                fuzzy = keep
            msgid, cur = [_unquote(line[6:])], None
            cur = msgid
        elif line.startswith("msgstr "):
            msgstr = [_unquote(line[7:])]
            cur = msgstr
        elif line.startswith('"') and cur is not None:
            cur.append(_unquote(line))
    flush()
    return out


def mo_bytes(catalog: dict[str, str]) -> bytes:
    """The ``.mo`` image of ``catalog`` (untranslated entries left out)."""
    items = sorted((k.encode(), v.encode()) for k, v in catalog.items() if v or k == "")
    ids = b"".join(k + b"\0" for k, _ in items)
    strs = b"".join(v + b"\0" for _, v in items)
    n = len(items)
    key_start = 7 * 4 + 16 * n
    val_start = key_start + len(ids)
    koffsets: list[int] = []
    voffsets: list[int] = []
    pos = 0
    for k, _ in items:
        koffsets += [len(k), key_start + pos]
        pos += len(k) + 1
    pos = 0
    for _, v in items:
        voffsets += [len(v), val_start + pos]
        pos += len(v) + 1
    header = struct.pack("Iiiiiii", 0x950412DE, 0, n, 7 * 4, 7 * 4 + n * 8, 0, 0)
    return header + struct.pack(f"{2 * n}i", *koffsets) + struct.pack(f"{2 * n}i", *voffsets) + ids + strs


def po_files() -> Iterable[Path]:
    return sorted(LOCALE.glob(f"*/LC_MESSAGES/{DOMAIN}.po"))


def _po_entry(text: str) -> str:
    import json

    ctx, sep, msgid = text.rpartition("\x04")
    head = f"msgctxt {json.dumps(ctx, ensure_ascii=False)}\n" if sep else ""
    return f'{head}msgid {json.dumps(msgid, ensure_ascii=False)}\nmsgstr ""\n'


def check() -> list[str]:
    """Problems with the shipped catalogues (empty: all good)."""
    texts = set(extract())
    problems = []
    for po in po_files():
        cat = parse_po(po)
        lang = po.parent.parent.name
        missing = sorted(t for t in texts if not cat.get(t))
        unused = sorted(k for k in cat if k and k not in texts)
        problems += [f"{lang}: no translation of {t!r}" for t in missing]
        problems += [f"{lang}: {t!r} is in the .po but no code uses it" for t in unused]
        mo = po.with_suffix(".mo")
        if not mo.exists() or mo.read_bytes() != mo_bytes(cat):
            problems.append(
                f"{lang}: {mo.name} is not the compiled {po.name} (run tools/compile_catalogue.py)"
            )
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="check; write nothing")
    ap.add_argument("--missing", metavar="LANG", help="print the untranslated texts of LANG as .po entries")
    args = ap.parse_args(argv)
    if args.missing:
        po = LOCALE / args.missing / "LC_MESSAGES" / f"{DOMAIN}.po"
        cat = parse_po(po) if po.exists() else {}
        for t in extract():
            if not cat.get(t):
                print(_po_entry(t))
        return 0
    if args.check:
        problems = check()
        for p in problems:
            print(p, file=sys.stderr)
        return 1 if problems else 0
    for po in po_files():
        po.with_suffix(".mo").write_bytes(mo_bytes(parse_po(po)))
        print(f"compiled {po.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

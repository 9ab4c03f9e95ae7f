"""The clinician's message catalogue (hil.i18n, hil/locale): every clinician text has its German
translation with the same placeholders, the shipped ``.mo`` is the compiled ``.po`` (and reads
as GNU msgfmt's does), and the language chosen reaches the screen and the report."""

from __future__ import annotations

import gettext
import math
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from rigs import load_tool

from hil import i18n

REPO = Path(__file__).resolve().parents[1]
PO = REPO / "hil" / "locale" / "de" / "LC_MESSAGES" / "rehab-hil.po"
TOOL = load_tool("compile_catalogue")


@pytest.fixture
def german() -> Iterator[None]:
    i18n.set_language("de")
    try:
        yield
    finally:
        i18n.set_language("en")


def test_the_shipped_catalogue_is_complete_and_compiled() -> None:
    assert TOOL.check() == []


def test_a_text_without_translation_is_found(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cat = TOOL.parse_po(PO)
    victim = "The exercise has started."
    assert cat[victim]
    locale = tmp_path / "locale" / "de" / "LC_MESSAGES"
    locale.mkdir(parents=True)
    text = PO.read_text(encoding="utf-8").replace(f'msgstr "{cat[victim]}"', 'msgstr ""')
    (locale / "rehab-hil.po").write_text(text, encoding="utf-8")
    monkeypatch.setattr(TOOL, "LOCALE", tmp_path / "locale")
    problems = TOOL.check()
    assert any(victim in p for p in problems) and any(".mo is not the compiled" in p for p in problems)


def test_translations_keep_their_placeholders() -> None:
    fields = re.compile(r"\{(\w*)(?:![rsa])?(?::[^}]*)?\}")
    for msgid, msgstr in TOOL.parse_po(PO).items():
        if msgid:
            assert sorted(fields.findall(msgid)) == sorted(fields.findall(msgstr)), (msgid, msgstr)


def test_our_mo_reads_as_gnu_msgfmts(tmp_path: Path) -> None:
    ours = gettext.GNUTranslations(open(PO.with_suffix(".mo"), "rb"))  # noqa: SIM115
    cat = TOOL.parse_po(PO)
    for msgid, msgstr in cat.items():
        if msgid:
            assert ours.gettext(msgid) == msgstr
    if shutil.which("msgfmt") is None:
        pytest.skip("GNU gettext's msgfmt is not installed")
    gnu_mo = tmp_path / "gnu.mo"
    subprocess.run(["msgfmt", "-c", "-o", str(gnu_mo), str(PO)], check=True, timeout=60)
    gnu = gettext.GNUTranslations(open(gnu_mo, "rb"))  # noqa: SIM115
    for msgid in cat:
        if msgid:
            assert gnu.gettext(msgid) == ours.gettext(msgid)


def test_the_language_is_chosen_per_site(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(i18n.LANGUAGE_ENV, "de")
    try:
        assert i18n.set_language() == "de"
        assert i18n._("patient") == "Patient"
    finally:
        monkeypatch.delenv(i18n.LANGUAGE_ENV)
        assert i18n.set_language() == "en"
    assert i18n._("patient") == "patient"
    with pytest.raises(ValueError, match="allowed: en, de"):
        i18n.set_language("fr")


def test_the_clinician_view_and_its_reasons_in_german(german: None) -> None:
    from hil.clinical import has_engineering_words, plain_reason
    from hil.dashboard.widgets import format_exercise_clinical, format_state_clinical, format_top_clinical

    held = "drive enabled; holding -0.7001 rad"
    assert (
        plain_reason(held, -math.pi / 2) == "Der Roboter ist eingeschaltet und hält den Arm bei 50° Flexion."
    )
    snap = {
        "state": "holding",
        "state_reason": held,
        "exercise": {"running": False, "rep_done": 0, "rep_planned": 10},
        "session": {"patient_id": "P0042", "side": "right", "therapist": "AW", "pain_last": 3},
    }
    state = format_state_clinical(snap).plain
    assert "hält den Arm still" in state and "warum:" in state and "50° Flexion" in state
    assert "Wiederholungen 0 von 10" in format_exercise_clinical(snap).plain
    top = format_top_clinical(snap).plain
    assert "(rechter Arm)" in top and "Therapeut/in AW" in top and "Schmerz 3/10" in top
    assert not has_engineering_words(state + top)


def test_the_key_bar_has_its_own_short_words(german: None) -> None:
    # the same English word, shorter where three lines of keys must fit 80 columns
    assert i18n.pgettext("key", "support") == "Stütze" and i18n._("support") == "Unterstützung"
    assert i18n.pgettext("key", "E-STOP") == "E-STOP"  # the e-stop key reads the same everywhere

"""The clinician's texts in a message catalogue (stdlib :mod:`gettext`): English, and German.

Every text a clinician reads (the dashboard's clinician view, its dialogs, the report's clinical
part) is written in English in the code and passed through :func:`_`; the translations live in
``hil/locale/<language>/LC_MESSAGES/rehab-hil.po``, compiled to ``.mo`` beside it
(``tools/compile_catalogue.py``; tests/test_i18n.py checks that the shipped ``.mo`` says what the
``.po`` says and that every clinician text has a translation).

The language is chosen per site: the environment variable :data:`LANGUAGE_ENV`
(``HIL_LANGUAGE=de``), or the dashboard's and the report's ``--language`` option. English is the
default, and the fallback for any text without a translation.
"""

from __future__ import annotations

import gettext
import os
from pathlib import Path

DOMAIN = "rehab-hil"
"""The catalogue's gettext domain (the ``.mo`` file's name)."""

LOCALE_DIR = Path(__file__).resolve().parent / "locale"
"""Where the catalogues are (shipped in the wheel)."""

LANGUAGE_ENV = "HIL_LANGUAGE"
"""The environment variable that chooses the site's language."""

LANGUAGES = ("en", "de")
"""The languages the catalogue has: English (the source texts) and German."""

_translation: gettext.NullTranslations = gettext.NullTranslations()
_language = "en"


def set_language(language: str | None = None) -> str:
    """Choose the language of every later :func:`_` call.

    Args:
        language: ``en`` or ``de``; None: :data:`LANGUAGE_ENV`, else English.

    Returns:
        The language in use.

    Raises:
        ValueError: a language the catalogue does not have (names the ones it has).
    """
    global _translation, _language
    lang = (language or os.environ.get(LANGUAGE_ENV) or "en").strip().lower()
    if lang not in LANGUAGES:
        raise ValueError(f"language {lang!r} is not in the catalogue (allowed: {', '.join(LANGUAGES)})")
    if lang == "en":
        _translation = gettext.NullTranslations()
    else:
        # fallback=False: a missing .mo for a listed language is a packaging error, said loudly
        _translation = gettext.translation(DOMAIN, localedir=str(LOCALE_DIR), languages=[lang])
    _language = lang
    return lang


def language() -> str:
    """The language in use."""
    return _language


def _(message: str) -> str:
    """The clinician's text ``message`` in the language in use (English if untranslated)."""
    return _translation.gettext(message)


def pgettext(context: str, message: str) -> str:
    """``message`` in ``context`` (``msgctxt`` in the catalogue): the same English word may need
    a shorter or another translation where it is shown (``key``: the key bar's labels)."""
    return _translation.pgettext(context, message)


def N_(message: str) -> str:
    """Mark ``message`` as a clinician text translated later, where it is shown (returns it as
    it is; tools/compile_catalogue.py collects it)."""
    return message


def ngettext(singular: str, plural: str, n: int) -> str:
    """Singular or plural of a text in the language in use."""
    return _translation.ngettext(singular, plural, n)


__all__ = [
    "DOMAIN",
    "LANGUAGES",
    "LANGUAGE_ENV",
    "LOCALE_DIR",
    "N_",
    "language",
    "ngettext",
    "pgettext",
    "set_language",
    "_",
]

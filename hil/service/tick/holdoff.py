"""The estimation hold-off: the one owner of "the estimators pause until ...".

Three stages start a pause: the drive-state stage (an irregular sample: one lost, or several at
once), the estimation stage (the arm off the reference, on the reference regressor) and the
command stage (a SYNC interval far from the period). The RTOB's one-period model is wrong for
the samples such an event spans, so the estimators skip them until the pause is over. Each of
those stages is given this one object in its constructor; the estimation stage asks it.
"""

from __future__ import annotations

from hil.core.hotpath import realtime

__all__ = ["Holdoff"]


class Holdoff:
    """A pause of the estimators, ``hold_s`` long from the event that starts it.

    Args:
        hold_s: How long one event pauses the estimators (``estimators.gap_holdoff_s``) (s).

    Attributes:
        hold_s: As given (s).
        until_s: The tick time the pause ends at; 0 before any event (s).
    """

    __slots__ = ("hold_s", "until_s")

    def __init__(self, hold_s: float) -> None:
        self.hold_s = hold_s
        self.until_s = 0.0

    @realtime
    def hold(self, from_s: float) -> None:
        """Pause from ``from_s`` for ``hold_s``; a later event replaces the pause it finds."""
        self.until_s = from_s + self.hold_s

    @realtime
    def active(self, t_s: float) -> bool:
        """The estimators are paused at ``t_s``."""
        return t_s < self.until_s

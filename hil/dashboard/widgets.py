"""Widgets and pure formatting helpers of the clinician's dashboard.

The formatting functions take a snapshot mapping (the ``{"type": "snapshot", ...}`` object of the
control socket, docs/reference/protocol.md) and return :class:`rich.text.Text`; they never raise on a
missing or malformed field: a value that is absent, not a number or not finite is shown as ``--``
(the service and the protocol module validate; the dashboard only shows what it got).

Every state is spelled out in words, so the view is readable without colour (``NO_COLOR``);
colour only adds emphasis.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from rich.text import Text
from textual.widgets import Static

from hil.clinical import (
    anatomical_zero_rad,
    estimate_phase,
    event_sentence,
    fmt_flexion,
    fmt_span,
    kind_name,
    plain_reason,
)
from hil.i18n import _

#: Text shown for a value that is missing, not a number or not finite.
MISSING = "--"

#: Braille dot bits for (column 0..1, row 0..3) inside one character cell (Unicode U+2800 block).
_BRAILLE_BITS: tuple[tuple[int, int, int, int], tuple[int, int, int, int]] = (
    (0x01, 0x02, 0x04, 0x40),
    (0x08, 0x10, 0x20, 0x80),
)
_BRAILLE_BASE = 0x2800
#: Glyph for the target where the angle trace does not cover it.
TARGET_GLYPH = "·"

#: Safety states (hil.service.safety, docs/design.md) and the style that emphasises them when colour is available.
STATE_STYLES: dict[str, str] = {
    "IDLE": "bold",
    "ENABLING": "bold yellow",
    "HOLDING": "bold cyan",
    "EXERCISING": "bold green",
    "STOPPING": "bold yellow",
    "FAULT": "bold white on red",
    "ESTOP": "bold white on red",
}


def num(value: Any) -> float | None:
    """Return ``value`` as a finite float, or None if it is missing, not a number or not finite."""
    if isinstance(value, bool) or value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def fmt(value: Any, spec: str = ".3g", unit: str = "") -> str:
    """Format a number with ``spec`` (and a unit), or :data:`MISSING`."""
    v = num(value)
    if v is None:
        return MISSING
    text = format(v, spec)
    return f"{text} {unit}" if unit else text


def fmt_deg(value_rad: Any, spec: str = "+.1f") -> str:
    """Format an angle given in rad as degrees (``"+12.3°"``), or :data:`MISSING`."""
    v = num(value_rad)
    return MISSING if v is None else f"{math.degrees(v):{spec}}°"


def fmt_duration(value_s: Any) -> str:
    """Format seconds as ``m:ss`` (or ``h:mm:ss``), or :data:`MISSING`."""
    v = num(value_s)
    if v is None or v < 0:
        return MISSING
    total = int(v)
    h, rem = divmod(total, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def sd_of(var: Any) -> float | None:
    """Standard deviation from a variance (None if missing or negative)."""
    v = num(var)
    return math.sqrt(v) if v is not None and v >= 0 else None


def _section(snapshot: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    value = snapshot.get(name)
    return value if isinstance(value, Mapping) else {}


def _line(*parts: tuple[str, str] | str) -> Text:
    text = Text(no_wrap=True, overflow="ellipsis")
    for part in parts:
        if isinstance(part, tuple):
            text.append(part[0], style=part[1])
        else:
            text.append(part)
    return text


def _join(lines: Iterable[Text]) -> Text:
    return Text("\n", no_wrap=True, overflow="ellipsis").join(list(lines))


# --------------------------------------------------------------------------------------------
# Panels (pure: snapshot -> Text)
# --------------------------------------------------------------------------------------------


def format_state(snapshot: Mapping[str, Any] | None) -> Text:
    """The safety state line: ``STATE EXERCISING  why: <reason of the last transition>``."""
    if snapshot is None:
        return _line(("STATE ", "bold"), (MISSING, "bold"), "  (no data from the service yet)")
    state = str(snapshot.get("state") or MISSING).upper()
    reason = str(snapshot.get("state_reason") or "")
    return _line(
        ("STATE ", "bold"),
        (f" {state} ", STATE_STYLES.get(state, "bold")),
        ("  why: ", "bold"),
        reason or MISSING,
    )


class RomTracker:
    """Range of motion achieved in the present (or the last) exercise, from the sampled angle.

    Uses the service's ``exercise.rom_achieved_min_rad/max_rad`` when it sends them (every 1 kHz
    sample after the blend from the hold angle; None until then); otherwise the min/max of
    ``theta_rad`` over the snapshots received while the exercise runs. Sampled at the
    subscription rate, a sinusoid's peak is under-read by at most pi^2 / (2 (rate period)^2) of
    its amplitude (0.3 % at 20 Hz and a 2 s period). Reset when an exercise starts.
    """

    __slots__ = ("min_rad", "max_rad", "_active")

    def __init__(self) -> None:
        self.min_rad: float | None = None
        self.max_rad: float | None = None
        self._active = False

    def feed(self, snapshot: Mapping[str, Any]) -> None:
        """Update from one snapshot."""
        ex = _section(snapshot, "exercise")
        running = bool(ex.get("running"))
        active = running or bool(ex.get("paused"))
        if active and not self._active:
            self.min_rad = self.max_rad = None
        self._active = active
        if "rom_achieved_min_rad" in ex and "rom_achieved_max_rad" in ex:
            # the service's own, from every sample after the blend (None: not on the trajectory yet)
            self.min_rad = num(ex.get("rom_achieved_min_rad"))
            self.max_rad = num(ex.get("rom_achieved_max_rad"))
            return
        theta = num(snapshot.get("theta_rad"))
        if running and theta is not None:
            self.min_rad = theta if self.min_rad is None else min(self.min_rad, theta)
            self.max_rad = theta if self.max_rad is None else max(self.max_rad, theta)


def _exercise_status(snapshot: Mapping[str, Any] | None, ex: Mapping[str, Any]) -> str:
    """``PAUSED``, ``RUNNING``, ``not running``, or :data:`MISSING` with no snapshot; ``ex`` its exercise section."""
    if ex.get("paused"):
        return "PAUSED"
    if ex.get("running"):
        return "RUNNING"
    if snapshot is None:
        return MISSING
    return "not running"


def format_exercise(snapshot: Mapping[str, Any] | None, rom: RomTracker | None = None) -> Text:
    """Exercise progress: running/paused, repetitions done/planned, time, ROM achieved, plan."""
    ex = _section(snapshot or {}, "exercise")
    status = _exercise_status(snapshot, ex)
    rep_done = num(ex.get("rep_done"))
    rep_planned = num(ex.get("rep_planned"))
    reps = f"{int(rep_done) if rep_done is not None else MISSING}/" + (
        f"{int(rep_planned)}" if rep_planned is not None else MISSING
    )
    lo = rom.min_rad if rom is not None else None
    hi = rom.max_rad if rom is not None else None
    span = fmt_deg(hi - lo, ".1f") if lo is not None and hi is not None else MISSING
    return _join(
        [
            _line(
                ("EXERCISE ", "bold"),
                (status, "bold"),
                "  reps ",
                (reps, "bold"),
                "  ",
                fmt_duration(ex.get("elapsed_s")),
            ),
            _line("ROM achieved ", fmt_deg(lo), "..", fmt_deg(hi), " (", (span, "bold"), ")"),
            _line(
                "plan: amp ",
                fmt_deg(ex.get("amplitude_rad"), ".1f"),
                " per ",
                fmt(ex.get("period_s"), ".3g", "s"),
                " ctr ",
                fmt_deg(ex.get("centre_rad"), "+.0f"),
            ),
        ]
    )


def format_estimates(snapshot: Mapping[str, Any] | None, max_rows: int = 4) -> Text:
    """Estimated J_H (kg m^2) and m_H g r_H (Nm) per estimator with their standard deviation,
    and the gravity support applied (level, feed-forward torque, active/trusted).

    The estimator feeding the feed-forward (``snapshot["ff_estimator"]``, if the service names
    it) is marked ``*`` and always listed; a diverged one is marked ``DIVERGED``.
    """
    snap = snapshot or {}
    estimates = _section(snap, "estimates")
    feeding = snap.get("ff_estimator")
    lines = [_line(("ESTIMATES", "bold"), "   J_H kg m2      mgr_H Nm")]
    names = [n for n in estimates if isinstance(estimates[n], Mapping)]
    if feeding in names and names.index(feeding) >= max_rows:
        names.remove(feeding)
        names.insert(0, feeding)
    rows = 0
    for name in names[:max_rows]:
        est = estimates[name]
        sd_j, sd_g = sd_of(est.get("var_j_h")), sd_of(est.get("var_g_h"))
        mark = "*" if name == feeding else " "
        label = f"{str(name)[:8]:<8}{mark}"
        if est.get("diverged"):
            lines.append(_line(label, (f"{fmt(est.get('j_h_kgm2'), '.4f'):>7} DIVERGED (frozen)", "bold")))
        else:
            lines.append(
                _line(
                    label,
                    (f"{fmt(est.get('j_h_kgm2'), '.4f'):>7}", "bold"),
                    f"±{fmt(sd_j, '.1e'):<7} ",
                    (f"{fmt(est.get('g_h_nm'), '.3f'):>6}", "bold"),
                    f"±{fmt(sd_g, '.1e')}",
                )
            )
        rows += 1
    if rows == 0:
        lines.append(_line(MISSING))
    level = num(snap.get("support_level"))
    level_text = MISSING if level is None else f"{level * 100:.0f}%"
    active = "ON" if snap.get("ff_active") else "OFF"
    trusted = "trusted" if snap.get("trusted") else "NOT trusted"
    if snapshot is None:
        active, trusted = MISSING, MISSING
    lines.append(
        _line(
            ("SUPPORT ", "bold"),
            (level_text, "bold"),
            " ff ",
            fmt(snap.get("ff_nm"), "+.2f", "Nm"),
            " ",
            (active, "bold"),
            " ",
            trusted,
        )
    )
    return _join(lines)


def format_loop(snapshot: Mapping[str, Any] | None) -> Text:
    """Loop health: rate, ticks, missed deadlines, wake-up jitter p50/p99/max, longest streak."""
    loop = _section(snapshot or {}, "loop")
    missed = num(loop.get("missed"))
    return _join(
        [
            _line(
                ("LOOP ", "bold"),
                fmt(loop.get("rate_hz"), ".0f", "Hz"),
                "  missed ",
                (MISSING if missed is None else f"{int(missed)}", "bold"),
                " streak ",
                fmt(loop.get("longest_miss_streak"), ".0f"),
            ),
            _line(
                "jitter us p50 ",
                fmt(loop.get("wake_p50_us"), ".0f"),
                " p99 ",
                fmt(loop.get("wake_p99_us"), ".0f"),
                " max ",
                fmt(loop.get("wake_max_us"), ".0f"),
            ),
        ]
    )


def format_bus(snapshot: Mapping[str, Any] | None) -> Text:
    """Bus health: drive state, statusword, heartbeat age, EMCY count, ignored frames, fault."""
    bus = _section(snapshot or {}, "bus")
    sw = num(bus.get("statusword"))
    sw_text = MISSING if sw is None else f"0x{int(sw):04X}"
    code = num(bus.get("fault_code"))
    fault_text = str(bus.get("fault_text") or "")
    if code:
        hex_code = f"0x{int(code):04X}"
        fault = (
            f"FAULT {fault_text}"
            if fault_text.upper().startswith(hex_code.upper())
            else f"FAULT {hex_code} {fault_text}".strip(),
            "bold",
        )
    else:
        fault = ("none", "")
    return _join(
        [
            _line(
                ("BUS ", "bold"), "drive ", (str(bus.get("drive_phase") or MISSING), "bold"), " sw ", sw_text
            ),
            _line(
                "heartbeat ",
                fmt(bus.get("heartbeat_age_s"), ".2f", "s"),
                " emcy ",
                fmt(bus.get("emcy_count"), ".0f"),
                " ignored ",
                fmt(bus.get("rx_ignored"), ".0f"),
            ),
            _line("fault ", fault),
        ]
    )


def format_session(snapshot: Mapping[str, Any] | None) -> Text:
    """Patient (pseudonymous ID) and session start, or that no session is open."""
    session = _section(snapshot or {}, "session")
    pid = session.get("patient_id")
    if not pid:
        return _line(("patient ", "bold"), "none (no session)")
    started = session.get("started_at")
    return _line(("patient ", "bold"), (str(pid), "bold"), " since ", local_clock(started))


def local_clock(iso: Any) -> str:
    """An ISO 8601 time (the service's, UTC) as local ``HH:MM:SS`` with the zone's name."""
    import datetime as _dt  # noqa: PLC0415

    if not isinstance(iso, str) or not iso:
        return MISSING
    try:
        ts = _dt.datetime.fromisoformat(iso)
    except ValueError:
        return iso
    if ts.tzinfo is None:
        ts = ts.replace(tzinfo=_dt.UTC)
    return ts.astimezone().strftime("%H:%M:%S %Z")


# --------------------------------------------------------------------------------------------
# Angle vs target plot
# --------------------------------------------------------------------------------------------


def render_braille_plot(
    t_s: Sequence[float],
    angle_deg: Sequence[float],
    target_deg: Sequence[float],
    *,
    width: int,
    height: int,
    window_s: float,
) -> tuple[list[str], float, float]:
    """Render angle (braille dots, connected) and target (``·`` glyphs) over the last ``window_s``.

    Args:
        t_s: Sample times, s, increasing.
        angle_deg: Measured joint angle per sample, degrees (None/non-finite samples are skipped).
        target_deg: Target angle per sample, degrees.
        width: Plot width in characters (>= 1).
        height: Plot height in characters (>= 1).
        window_s: Time span shown, s (> 0); the right edge is the newest sample.

    Returns:
        (rows of text, each ``width`` characters; y value at the top row; y value at the bottom row),
        degrees.
    """
    width, height = max(1, width), max(1, height)
    n_cols, n_rows = 2 * width, 4 * height
    cells = [[0] * width for _ in range(height)]
    target_cells = [[False] * width for _ in range(height)]
    values = [v for v in list(angle_deg) + list(target_deg) if v is not None and math.isfinite(v)]
    if not t_s or not values:
        return [" " * width for _ in range(height)], 1.0, -1.0
    lo, hi = min(values), max(values)
    if hi - lo < 10.0:  # at least a 10 degree span, centred
        mid = 0.5 * (hi + lo)
        lo, hi = mid - 5.0, mid + 5.0
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    t_end = t_s[-1]
    t_start = t_end - window_s

    def y_dot(v: float) -> int:
        r = int(round((hi - v) / (hi - lo) * (n_rows - 1)))
        return min(n_rows - 1, max(0, r))

    last_a: dict[int, float] = {}
    last_t: dict[int, float] = {}
    for t, a, r in zip(t_s, angle_deg, target_deg, strict=True):
        if t < t_start:
            continue
        col = int((t - t_start) / window_s * (n_cols - 1) + 0.5)
        col = min(n_cols - 1, max(0, col))
        if a is not None and math.isfinite(a):
            last_a[col] = a
        if r is not None and math.isfinite(r):
            last_t[col] = r
    prev: int | None = None
    prev_col: int | None = None
    for col in sorted(last_a):
        row = y_dot(last_a[col])
        if prev is not None and prev_col is not None and col - prev_col <= 2:
            a0, a1 = sorted((prev, row))
            rows = range(a0, a1 + 1)
        else:
            rows = range(row, row + 1)
        for rr in rows:
            cells[rr // 4][col // 2] |= _BRAILLE_BITS[col % 2][rr % 4]
        prev, prev_col = row, col
    for col, v in last_t.items():
        target_cells[y_dot(v) // 4][col // 2] = True
    out = []
    for cy in range(height):
        row_chars = []
        for cx in range(width):
            bits = cells[cy][cx]
            if bits:
                row_chars.append(chr(_BRAILLE_BASE + bits))
            elif target_cells[cy][cx]:
                row_chars.append(TARGET_GLYPH)
            else:
                row_chars.append(" ")
        out.append("".join(row_chars))
    return out, hi, lo


class AnglePlot(Static):
    """Joint angle (braille trace) and target (``·``) over the last ``window_s`` seconds, in degrees,
    with a y-axis scale and a legend. Fed by :meth:`add_sample`; redrawn by :meth:`redraw`."""

    DEFAULT_CSS = """
    AnglePlot { height: 1fr; min-height: 6; }
    """

    def __init__(self, *, window_s: float = 10.0, max_samples: int = 2000, **kwargs: Any) -> None:
        super().__init__("", **kwargs)
        self.window_s = window_s
        self._t: deque[float] = deque(maxlen=max_samples)
        self._a: deque[float] = deque(maxlen=max_samples)
        self._r: deque[float] = deque(maxlen=max_samples)
        self.stale = False
        #: Plain text of the last rendering (for tests and logs).
        self.plain = ""

    def add_sample(self, t_s: Any, theta_rad: Any, theta_ref_rad: Any, zero_rad: float = 0.0) -> None:
        """Append one sample (rad), plotted as elbow flexion ``theta - zero_rad`` in degrees
        (:mod:`hil.clinical`); out-of-order or missing times reset the trace."""
        t = num(t_s)
        if t is None:
            return
        if self._t and t < self._t[-1]:  # the service restarted: start a new trace
            self.clear()
        a, r = num(theta_rad), num(theta_ref_rad)
        self._t.append(t)
        self._a.append(math.degrees(a - zero_rad) if a is not None else float("nan"))
        self._r.append(math.degrees(r - zero_rad) if r is not None else float("nan"))

    def clear(self) -> None:
        """Forget every sample."""
        self._t.clear()
        self._a.clear()
        self._r.clear()

    def redraw(self) -> None:
        """Re-render the plot to the widget's present size."""
        width = max(10, self.size.width - 6)
        height = max(2, self.size.height - 1)
        rows, top, bottom = render_braille_plot(
            self._t, self._a, self._r, width=width, height=height, window_s=self.window_s
        )
        text = Text(no_wrap=True, overflow="crop")
        have = top > bottom
        for i, row in enumerate(rows):
            if have and i == 0:
                label = f"{top:+4.0f}°"
            elif have and i == len(rows) - 1:
                label = f"{bottom:+4.0f}°"
            else:
                label = "     "
            text.append(label + "|")
            text.append(row, style="dim" if self.stale else "bold")
            text.append("\n")
        angle = self._a[-1] if self._a else float("nan")
        target = self._r[-1] if self._r else float("nan")
        text.append(_("flexion") + " ", style="bold")
        text.append(f"{angle:+.1f}°" if math.isfinite(angle) else MISSING, style="bold")
        target_word = _("target")
        text.append(
            f" ⠿  {target_word} {target:+.1f}°" if math.isfinite(target) else f" ⠿  {target_word} {MISSING}"
        )
        text.append(f" {TARGET_GLYPH}  {self.window_s:.0f}s" + ("  STALE" if self.stale else ""))
        self.plain = text.plain
        self.update(text)


class KeyBar(Static):
    """The key bindings, always on screen; wrapped between bindings, never inside one."""

    DEFAULT_CSS = """
    KeyBar { height: 2; }
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("", **kwargs)
        self._keys: tuple[tuple[str, str], ...] = ()

    def set_keys(self, keys: Sequence[tuple[str, str]]) -> None:
        """Show ``(key, label)`` pairs."""
        self._keys = tuple(keys)
        self.refresh(layout=False)

    def on_resize(self) -> None:
        self.refresh()

    def render(self) -> Text:
        width = max(20, self.size.width or 80)
        text = Text(no_wrap=True, overflow="ellipsis")
        col = 0
        for key, label in self._keys:
            item_len = len(key) + 2 + 1 + len(label)
            if col and col + 2 + item_len > width:
                text.append("\n")
                col = 0
            elif col:
                text.append("  ")
                col += 2
            style = "bold reverse" if label.upper().startswith("E-STOP") else "bold"
            text.append(f"[{key}]", style=style)
            text.append(f" {label}")
            col += item_len
        return text


# --------------------------------------------------------------------------------------------
# The clinician's view (plain language, clinical units)
# --------------------------------------------------------------------------------------------

#: What each safety state means, in plain words.
STATE_MEANING: dict[str, str] = {
    "IDLE": "drive off, the arm is free",
    "ENABLING": "switching the drive on",
    "HOLDING": "holding the arm still",
    "EXERCISING": "moving the arm through the exercise",
    "STOPPING": "lowering the arm to rest, then drive off",
    "FAULT": "stopped by a fault - see why, then [a]",
    "ESTOP": "EMERGENCY STOP - check the patient, then [a]",
}

#: Plain names of the estimated quantities and one-line explanations (hil.service.report uses the same).
ARM_WEIGHT_LABEL = "arm weight (gravity torque)"
ARM_WEIGHT_EXPLAINED = "weight of the forearm, at the elbow"
INERTIA_LABEL = "forearm inertia"
INERTIA_EXPLAINED = "how hard the forearm is to move"


def confidence(value: Any, var: Any) -> tuple[str, str]:
    """``(bars, word)`` of an estimate's confidence from its relative standard deviation:
    ``###`` good (< 5 %), ``##-`` fair (< 20 %), ``#--`` low (otherwise or unknown)."""
    v, sd = num(value), sd_of(var)
    if v is None or sd is None or v == 0:
        return "■□□", _("low")
    rel = abs(sd / v)
    pct = f"±{max(1, round(100 * rel))} %" if rel < 10 else _("spread unknown")
    if rel < 0.05:
        return "■■■", f"{_('good')} ({pct})"
    if rel < 0.20:
        return "■■□", f"{_('fair')} ({pct})"
    return "■□□", f"{_('low')} ({pct})"


def format_state_clinical(
    snapshot: Mapping[str, Any] | None, *, state: str | None = None, plain: bool = True
) -> Text:
    """``STATE  EXERCISING  moving the arm ...  why: <reason in plain words>`` (``state``
    overrides the snapshot's). The service's reason is translated (:func:`hil.clinical.plain_reason`);
    ``plain=False`` (the engineer view) shows it as the service worded it."""
    if snapshot is None and state is None:
        return _line(("STATE ", "bold"), (MISSING, "bold"), _("  (no data from the service yet)"))
    st = (state or str((snapshot or {}).get("state") or MISSING)).upper()
    raw = (snapshot or {}).get("state_reason")
    reason = plain_reason(raw, anatomical_zero_rad(snapshot)) if plain else str(raw or "")
    meaning = STATE_MEANING.get(st, "")
    text = _line(
        ("STATE ", "bold"),
        (f" {st} ", STATE_STYLES.get(st, "bold")),
        "  ",
        _(meaning) if meaning else "",
        ("  " + _("why:") + " ", "bold"),
        reason or MISSING,
    )
    text.no_wrap = False  # two lines: the plain reason is a sentence, shown whole
    return text


def exercise_reps(snapshot: Mapping[str, Any] | None) -> tuple[int | None, int | None, bool]:
    """``(done, planned, of the last exercise)``: while none runs, the last one's count (it
    survives an e-stop: ``last_rep_done``), else the present one's."""
    ex = _section(snapshot or {}, "exercise")
    active = bool(ex.get("running")) or bool(ex.get("paused"))
    if not active and num(ex.get("last_rep_done")) is not None:
        done, planned = num(ex.get("last_rep_done")), num(ex.get("last_rep_planned"))
        return (int(done) if done is not None else None, int(planned) if planned is not None else None, True)
    done, planned = num(ex.get("rep_done")), num(ex.get("rep_planned"))
    return (int(done) if done is not None else None, int(planned) if planned is not None else None, False)


def format_feedback(snapshot: Mapping[str, Any] | None) -> Text | None:
    """The sensor feedback's freshness if the service reports it (``feedback: {fresh, age_s}``)."""
    fb = _section(snapshot or {}, "feedback")
    if not fb:
        return None
    age = num(fb.get("age_s"))
    if fb.get("fresh", True):
        return _line(  # short: it shares the 80-column angle line with the flexion and target
            "sensor ", ("live", "bold"), f" ({age * 1000:.0f} ms)" if age is not None else ""
        )
    return _line(
        ("sensor feedback STALE", "bold reverse"),
        f" {age:.2f} s old, extrapolated" if age is not None else " (extrapolated)",
    )


def _pct(value: Any) -> str:
    v = num(value)
    return MISSING if v is None else f"{100 * v:.0f} %"


def format_exercise_clinical(snapshot: Mapping[str, Any] | None, rom: RomTracker | None = None) -> Text:
    """The exercise in clinical units: kind, status, repetitions, time, range achieved and
    planned as elbow flexion (0° = full extension)."""
    zero = anatomical_zero_rad(snapshot)
    ex = _section(snapshot or {}, "exercise")
    status = _exercise_status(snapshot, ex)
    status = {"RUNNING": _("RUNNING"), "PAUSED": _("PAUSED"), "not running": _("not running")}.get(
        status, status
    )
    done, planned, last = exercise_reps(snapshot)
    reps = _("{done} of {planned}").format(
        done=MISSING if done is None else done, planned=MISSING if planned is None else planned
    )
    lo = rom.min_rad if rom is not None else None
    hi = rom.max_rad if rom is not None else None
    achieved = (
        f"{fmt_flexion(lo, zero)} - {fmt_flexion(hi, zero)}" if lo is not None and hi is not None else MISSING
    )
    span = fmt_span(hi - lo, spec=".1f") if lo is not None and hi is not None else ""
    plo, phi = num(ex.get("rom_min_rad")), num(ex.get("rom_max_rad"))
    planned_rng = (
        f"{fmt_flexion(plo, zero)} - {fmt_flexion(phi, zero)}"
        if plo is not None and phi is not None
        else MISSING
    )
    pspan = fmt_span(phi - plo) if plo is not None and phi is not None else ""
    kind = ex.get("kind")
    return _join(
        [
            _line(
                (_("EXERCISE") + " ", "bold"),
                (status, "bold"),
                f" {kind_name(kind)}" if kind else "",
                "  ",
                fmt_duration(ex.get("elapsed_s")),
            ),
            _line(
                _("repetitions") + " ",
                (reps, "bold"),
                (" " + _("(last exercise)")) if last else "",
                ", " + _("{s} each").format(s=fmt(ex.get("period_s"), ".3g", "s")),
            ),
            _line(_("range achieved") + " ", (achieved, "bold"), f" ({span})" if span else ""),
            _line(_("planned") + " ", planned_rng, f" ({pspan})" if pspan else ""),
        ]
    )


def format_support_clinical(snapshot: Mapping[str, Any] | None) -> Text:
    """Gravity support and how sure the arm's estimate is, in plain words (no units: the
    numbers are in the engineer view)."""
    snap = snapshot or {}
    level = num(snap.get("support_level"))
    level_text = MISSING if level is None else f"{level * 100:.0f} %"
    if snapshot is None:
        on = MISSING
    elif snap.get("ff_active"):
        on = _("on")
    else:
        on = _("off")
    learn = "" if snapshot is None else ("" if snap.get("trusted") else " " + _("(still learning)"))
    estimates = _section(snap, "estimates")
    name = snap.get("ff_estimator")
    est = estimates.get(name) if isinstance(name, str) else None
    est = est if isinstance(est, Mapping) else {}
    g_bars, g_word = confidence(est.get("g_h_nm"), est.get("var_g_h"))
    j_bars, j_word = confidence(est.get("j_h_kgm2"), est.get("var_j_h"))
    diverged = bool(est.get("diverged"))
    unusable = _("NOT USABLE (diverged)")
    lines = [
        _line((_("GRAVITY SUPPORT") + " ", "bold"), (level_text, "bold"), f" {on}{learn}"),
        _line(_(ARM_WEIGHT_LABEL) + " ", (g_bars, "bold"), " ", unusable if diverged else g_word),
        _line(_(INERTIA_LABEL) + " ", (j_bars, "bold"), " ", unusable if diverged else j_word),
    ]
    fb = format_feedback(snapshot)
    if fb is not None and not _section(snap, "feedback").get("fresh", True):
        lines.append(fb)  # the clinician hears of the sensor only when it is stale
    return _join(lines)


def format_interaction_clinical(snapshot: Mapping[str, Any] | None) -> Text | None:
    """What the therapist reads of the patient's own work (the snapshot's ``interaction``
    mapping): range the patient moved, the robot's share of the work, the assistance, spasms
    and obstacles with the last one in plain words, and where the arm estimate comes from.
    None when the service sends no ``interaction`` (an older service: the panel is left out)."""
    inter = (snapshot or {}).get("interaction")
    if not isinstance(inter, Mapping):
        return None
    zero = anatomical_zero_rad(snapshot)
    rom = inter.get("active_rom_rad")
    moved = MISSING
    if (
        isinstance(rom, (list, tuple))
        and len(rom) == 2
        and num(rom[0]) is not None
        and num(rom[1]) is not None
    ):
        lo, hi = float(rom[0]), float(rom[1])
        moved = f"{fmt_flexion(lo, zero)} - {fmt_flexion(hi, zero)} ({fmt_span(hi - lo)})"
    lines = [_line((_("PATIENT") + " ", "bold"), _("moved") + " ", (moved, "bold"))]
    share = _pct(inter.get("robot_work_share"))
    parts: list[tuple[str, str] | str] = [_("robot did") + " ", (share, "bold"), " " + _("of the work")]
    if num(inter.get("assist_level")) is not None:
        parts += ["  " + _("assistance") + " ", (_pct(inter.get("assist_level")), "bold")]
    lines.append(_line(*parts))
    events = num(inter.get("events"))
    n = 0 if events is None else int(events)
    last = inter.get("last_event")
    count = _("spasms/obstacles") + f" {n}"
    if isinstance(last, Mapping):
        count += "  " + _("last at") + f" {fmt_flexion(last.get('angle_rad'), zero)}"
    lines.append(_line(count))
    if inter.get("yielded"):
        lines.append(_line((_("YIELDED: the robot holds the arm softly"), "bold reverse")))
    if isinstance(last, Mapping):
        lines.append(_line(event_sentence(last, zero)))
    phase = estimate_phase(inter.get("estimate_phase"))
    if phase:
        lines.append(_line(_("estimate") + ": " + phase))
    return _join(lines)


def format_interaction_engineer(snapshot: Mapping[str, Any] | None) -> Text | None:
    """The ``interaction`` mapping in SI for the engineer (None when the service sends none).

    One line in a passive exercise with nothing to report, so that LOOP and BUS still fit an
    80x24 terminal; a second line (assistance, the robot's share, events) once there is more."""
    inter = (snapshot or {}).get("interaction")
    if not isinstance(inter, Mapping):
        return None
    lines = [
        _line(
            ("INTERACTION ", "bold"),
            str(inter.get("kind") or MISSING),
            " tau_p ",
            (fmt(inter.get("patient_torque_nm"), "+.2f"), "bold"),
            "±",
            fmt(inter.get("patient_torque_sigma_nm"), ".2f", "Nm"),
        )
    ]
    quiet = (
        str(inter.get("kind") or "passive") == "passive"
        and not inter.get("events")
        and not inter.get("yielded")
    )
    if not quiet:
        lines.append(
            _line(
                "lim ",
                fmt(inter.get("interaction_limit_nm"), ".1f", "Nm"),
                " asst ",
                fmt(inter.get("assist_level"), ".2f"),
                " share ",
                fmt(inter.get("robot_work_share"), ".2f"),
                " ev ",
                fmt(inter.get("events"), ".0f"),
                (" YIELDED", "bold") if inter.get("yielded") else "",
            )
        )
    return _join(lines)


def format_top_clinical(snapshot: Mapping[str, Any] | None, now_s: float | None = None) -> Text:
    """The session for the clinician: patient (arm side), the session clock (time since the
    session started, from the service's start time), the therapist and the last pain rating."""
    session = _section(snapshot or {}, "session")
    pid = session.get("patient_id")
    if not pid:
        return _line((_("patient") + " ", "bold"), _("none (no session)"))
    side = {"left": _("left arm"), "right": _("right arm")}.get(str(session.get("side") or ""), "")
    text = _line((_("patient") + " ", "bold"), (str(pid), "bold"), f" ({side})" if side else "")
    text.append("  " + _("session") + " ")
    text.append(session_clock(session.get("started_at"), now_s), style="bold")
    therapist = session.get("therapist")
    text.append("  " + _("therapist") + " ")
    text.append(str(therapist) if therapist else MISSING, style="bold" if therapist else "")
    pain = num(session.get("pain_last"))
    text.append("  " + _("pain") + " ")
    text.append(MISSING if pain is None else f"{int(pain)}/10", style="bold")
    return text


def session_clock(started_at: Any, now_s: float | None = None) -> str:
    """Time since the session started (``m:ss`` / ``h:mm:ss``), or :data:`MISSING`."""
    import datetime as _dt  # noqa: PLC0415

    if not isinstance(started_at, str) or not started_at:
        return MISSING
    try:
        ts = _dt.datetime.fromisoformat(started_at)
    except ValueError:
        return MISSING
    if ts.tzinfo is None:
        ts = ts.replace(tzinfo=_dt.UTC)
    now = time.time() if now_s is None else now_s
    return fmt_duration(max(0.0, now - ts.timestamp()))


def local_time_text(epoch_s: float | None = None) -> str:
    """Local wall-clock time ``HH:MM:SS`` (now, or of ``epoch_s``)."""
    return time.strftime("%H:%M:%S", time.localtime(epoch_s))

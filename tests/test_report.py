"""Session reports made by the service from its 1 kHz session file (``hil.service.report``).

The service runs in lockstep against the real simulated drive on a virtual bus (as in
test_service.py); a patient session with a therapist, a note, a pain rating, an exercise and an
e-stop is ended, and the service's own report child writes the HTML and the PDF. The HTML is
rendered in headless Chromium (Debian's ``chromium``) and the screenshot checked; the PDF's pages
and text are checked with ``pdftotext``/``pdfinfo`` (poppler-utils). Both are installed by
tools/setup.sh.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from rigs import open_and_start, run_ticks, service_config

from hil.service.hilservice import HilService
from hil.service.safety import SupervisorState as S

pytestmark = pytest.mark.timeout(300)


def make_cfg(channel: str, tmp_path: Path) -> Any:
    """The rig's config (tests/rigs.py), the exercise started by command."""
    return service_config(channel, tmp_path, exercise={"autostart": False})


def ok(svc: HilService, cmd: str, args: dict[str, Any] | None = None) -> Any:
    good, reason, data = svc.execute(cmd, args or {})
    assert good, (cmd, reason)
    return data


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(html: Path, png: Path, width: int = 1000, height: int = 1400) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            chromium() or "chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-dev-shm-usage",
            "--hide-scrollbars",
            f"--user-data-dir={png.parent / 'chromium-profile'}",
            f"--window-size={width},{height}",
            f"--screenshot={png}",
            html.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )


def dump_dom(html: Path, tmp: Path) -> str:
    r = subprocess.run(
        [
            chromium() or "chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-dev-shm-usage",
            f"--user-data-dir={tmp / 'chromium-profile-dom'}",
            "--dump-dom",
            html.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_session_commands_refused_without_a_session_and_checked(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    from hil.service.protocol import ProtocolError, parse_command

    svc = HilService(make_cfg(virtual_channel, tmp_path), install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 10)
        good, reason, _ = svc.execute("add_note", {"text": "hello"})
        assert not good and "no session" in reason
        ok(svc, "start_session", {"patient_id": "P0042"})
        good, reason, _ = svc.execute("report_pain", {"level": 11})
        assert not good and "0-10" in reason
        good, reason, _ = svc.execute("set_therapist", {"name": "A\nB"})
        assert not good and "one line" in reason
        ok(svc, "report_pain", {"level": 3})
    finally:
        svc.close()
    # the protocol checks the same on the socket
    with pytest.raises(ProtocolError, match=r"0, 10"):
        parse_command({"id": 1, "cmd": "report_pain", "args": {"level": 12}})
    with pytest.raises(ProtocolError, match="1-1000"):
        parse_command({"id": 1, "cmd": "add_note", "args": {"text": "x" * 1001}})
    assert (
        parse_command({"id": 1, "cmd": "add_note", "args": {"text": "P T said: fine"}}).args["text"]
        == "P T said: fine"
    )


def test_service_report_from_the_session_file(sim: Any, virtual_channel: str, tmp_path: Path) -> None:
    from hil.patients.store import PatientStore, default_patient_root
    from hil.service.report import load_patient_session, summarize

    cfg = make_cfg(virtual_channel, tmp_path)
    svc = HilService(cfg, install_signal_handlers=False)
    svc.reports.finish_timeout_s = 280.0  # a loaded test machine; the service's own default is 10 s
    try:
        open_and_start(svc)
        run_ticks(svc, 20)
        ok(svc, "start_session", {"patient_id": "P0042"})
        ok(svc, "set_therapist", {"name": "Dr. A. Weber"})
        ok(svc, "add_note", {"text": "patient slept badly; started gently"})
        ok(
            svc,
            "set_exercise",
            {
                "amplitude_rad": math.radians(25.0),
                "centre_rad": math.radians(20.0),
                "period_s": 2.0,
                "repetitions": 3,
            },
        )
        ok(svc, "set_support", {"level": 0.6})
        ok(svc, "start_exercise")
        run_ticks(svc, 12000)  # enable, blend up from the rest angle (-40 deg), 3 repetitions, finish
        snap = svc.snapshot()
        ex = snap["exercise"]
        dash_lo, dash_hi = ex["rom_achieved_min_rad"], ex["rom_achieved_max_rad"]
        assert dash_lo is not None and dash_hi is not None
        assert ex["last_rep_done"] == 3
        # a second exercise, stopped by an e-stop: its repetition count survives the e-stop
        ok(svc, "set_exercise", {"repetitions": 5})
        ok(svc, "start_exercise")
        run_ticks(svc, 4500)
        reps_before = svc.snapshot()["exercise"]["last_rep_done"]
        assert reps_before >= 1
        ok(svc, "estop")
        run_ticks(svc, 50)
        assert svc.sup.state is S.ESTOP
        after = svc.snapshot()["exercise"]
        assert after["last_rep_done"] == reps_before and after["last_rep_planned"] == 5
        dash2_lo, dash2_hi = after["rom_achieved_min_rad"], after["rom_achieved_max_rad"]
        ok(svc, "report_pain", {"level": 4})
        rec = ok(svc, "end_session")
        report_dir = Path(rec["report_dir"])
        assert report_dir.parent.parent == Path(cfg.telemetry.data_dir) / "reports"
    finally:
        svc.close()  # the session file is complete: the service's report child runs now
    events = svc.reports.done
    assert events and events[-1]["ok"], events
    html_path, pdf_path = Path(events[-1]["html"]), Path(events[-1]["pdf"])
    assert html_path.parent == report_dir and pdf_path.parent == report_dir

    # the numbers: ROM counted on the exercise's own trajectory = the dashboard's (the service's);
    # the session file stores angles as float32 (format 2): equal to float32's resolution,
    # about 1e-6 degrees, far below the encoder's 0.009 degree step
    ps = load_patient_session(svc.session_file)
    s = summarize(ps)
    assert s.patient_id == "P0042" and s.therapist == "Dr. A. Weber" and s.complete
    assert [e.repetitions_planned for e in s.exercises] == [3, 5]
    assert [e.repetitions_done for e in s.exercises] == [3, reps_before]
    e1, e2 = s.exercises
    assert e1.rom_min_deg == pytest.approx(math.degrees(dash_lo), abs=1e-5)
    assert e1.rom_max_deg == pytest.approx(math.degrees(dash_hi), abs=1e-5)
    assert e2.rom_min_deg == pytest.approx(math.degrees(dash2_lo), abs=1e-5)
    assert e2.rom_max_deg == pytest.approx(math.degrees(dash2_hi), abs=1e-5)
    # ... and not the blend up from rest (-40 deg): the planned range is -5..+45 deg
    assert e1.rom_min_deg > -10.0 and 35.0 < e1.rom_max_deg < 50.0
    assert e1.range_min_deg == pytest.approx(-5.0) and e1.range_max_deg == pytest.approx(45.0)
    assert s.support_pct == pytest.approx(60.0, abs=0.5)
    assert [p for _, p in s.pain] == [4]

    # the progress record (beside the patient history) and `hil patients`
    store = PatientStore(default_patient_root(cfg.telemetry.data_dir))
    prog = store.progress("P0042")
    assert len(prog) == 1 and prog[0].repetitions_done == 3 + reps_before and prog[0].pain == 4
    assert prog[0].rom_min_deg == pytest.approx(min(e1.rom_min_deg, e2.rom_min_deg))
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "patients",
            "P0042",
            "--root",
            str(store.root),
            "--json",
            "--plot",
            str(tmp_path / "progress.png"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["progress"][0]["repetitions_done"] == 3 + reps_before
    assert (tmp_path / "progress.png").stat().st_size > 5000

    # `hil report FILE` makes it again: the same session, the same place, no duplicate progress
    again = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "report",
            str(svc.session_file),
            "--data-dir",
            str(cfg.telemetry.data_dir),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["html"] == str(html_path)
    assert len(store.progress("P0042")) == 1
    # `hil report` writes the patient's history only when asked (--record-progress); the
    # service's own report asked for the record above
    store._progress_path("P0042").unlink()

    def report_again(*extra: str) -> None:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "hil.cli",
                "report",
                str(svc.session_file),
                "--data-dir",
                str(cfg.telemetry.data_dir),
                "--json",
                *extra,
            ],
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert r.returncode == 0, r.stderr

    report_again()
    assert store.progress("P0042") == []
    report_again("--record-progress")
    assert len(store.progress("P0042")) == 1

    # self-contained HTML: images embedded, no link to anything outside
    text = html_path.read_text(encoding="utf-8")
    assert text.count("data:image/png;base64,") >= 3
    assert not re.search(r'src="(?!data:)', text) and "href=" not in text
    for needle in (
        "P0042",
        "Dr. A. Weber",
        "patient slept badly",
        "pain 4 / 10",
        "arm weight (gravity torque)",
        "forearm inertia",
        "Progress over sessions",
        "3 / 3",
        f"{e1.rom_max_deg - e1.rom_min_deg:.1f}°",
    ):
        assert needle in text, needle
    assert re.search(r"UTC[+-]\d{4}", text), "local time without its zone"

    check_pdf(pdf_path, e1)
    check_html_in_chromium(html_path, tmp_path)


def check_pdf(pdf_path: Path, e1: Any) -> None:
    if shutil.which("pdftotext") is None or shutil.which("pdfinfo") is None:
        pytest.skip("poppler-utils (pdftotext, pdfinfo) not installed: tools/setup.sh installs them")
    info = subprocess.run(["pdfinfo", str(pdf_path)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    pages = int(re.search(r"Pages:\s+(\d+)", info.stdout).group(1))
    assert pages >= 2, info.stdout  # the clinical part, then the engineering appendix on its own page
    txt = subprocess.run(
        ["pdftotext", "-layout", str(pdf_path), "-"], capture_output=True, text=True, timeout=60
    )
    assert txt.returncode == 0, txt.stderr
    for needle in (
        "Session report: patient P0042",
        "Dr. A. Weber",
        "patient slept badly",
        "arm weight (gravity torque)",
        "Progress over sessions",
        "elbow angle",
        f"{e1.rom_max_deg - e1.rom_min_deg:.1f}°",
    ):
        assert needle in txt.stdout, needle


def check_html_in_chromium(html_path: Path, tmp_path: Path) -> None:
    if chromium() is None:
        pytest.skip("chromium not installed (Debian package 'chromium'; tools/setup.sh installs it)")
    png = tmp_path / "shot" / "report.png"
    png.parent.mkdir()
    r = screenshot(html_path, png)
    assert r.returncode == 0 and png.exists(), r.stderr[-2000:]
    from PIL import Image

    with Image.open(png) as im:
        assert im.size == (1000, 1400)
        gray = im.convert("L")
        hist = gray.histogram()
    # a rendered page, not a blank one: most of it white, a real share of dark text and plot lines
    dark = sum(hist[:128]) / (1000 * 1400)
    assert 0.005 < dark < 0.5, dark
    dom = dump_dom(html_path, tmp_path)
    for needle in ("Session report: patient P0042", "range of motion achieved", "Dr. A. Weber"):
        assert needle in dom, needle
    # every embedded image decoded (naturalWidth > 0 would need JS; the DOM keeps the data URIs)
    assert dom.count("data:image/png;base64,") >= 3

"""The shipped rehab-hil.service under a real systemd: it reaches "active" (``Type=notify``: only
after the service's READY=1) and systemd's watchdog restarts it when its loop stops.

PID 1 here is not systemd, so ``tools/uml-vcan.sh --systemd DIR`` boots user-mode-linux with the
Debian systemd as PID 1, loading only the units of DIR. DIR holds:

- ``rehab-hil.service``: the shipped unit, byte for byte, and ``rehab-hil.sysusers.conf`` (the
  shipped one: the unit's ``User=rehab-hil`` is created with systemd-sysusers inside UML);
- a drop-in that changes only what differs between the lab PC and this machine: the interpreter
  and the config in ExecStartPre/ExecStart (the simulated drive's profile, ``--lockstep``) and
  CPUAffinity (UML has one CPU; the shipped CPU 2 does not exist there). Type, NotifyAccess,
  WatchdogSec, Restart, RestartSec, the user and the hardening are the shipped ones;
- the simulated drive as a second unit, on vcan0 (up before systemd starts; no udev, so the
  unit's ``sys-subsystem-net-devices-can0.device`` is masked);
- a checker (the command uml-vcan runs as a unit) that starts the service, records when it is
  active, keeps it running past WatchdogSec (the pings keep it alive), SIGSTOPs its main PID,
  times systemd's watchdog kill and the restart, and writes result.json into DIR.

The service runs as the unprivileged ``rehab-hil`` with ``ProtectHome=yes``; the checkout's venv
may point at an interpreter under /root, so the units use a venv of the system's python of the
same version (``--without-pip``) that adds the checkout's site-packages.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tools" / "uml-vcan.sh"
UNIT = ROOT / "config" / "systemd" / "rehab-hil.service"
SYSUSERS = ROOT / "config" / "systemd" / "rehab-hil.sysusers.conf"
INSIDE = "/run/uml-vcan/dir"  # DIR as the units and the checker see it inside UML
RUN_TIMEOUT_S = 120

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]

CHECKER = r'''
"""Runs inside UML as a unit of the systemd booted by tools/uml-vcan.sh --systemd."""
import json, os, signal, subprocess, sys, time

D = os.environ["UML_VCAN_DIR"]
SVC = "rehab-hil.service"
PROPS = ["ActiveState", "SubState", "Result", "MainPID", "NRestarts", "StatusText", "Type",
         "NotifyAccess", "WatchdogUSec", "Restart", "RestartUSec", "User", "ExecMainStatus"]
t0 = time.monotonic()
out = {"events": [], "ok": False}


def now():
    return round(time.monotonic() - t0, 3)


def show(unit=SVC):
    text = subprocess.run(["systemctl", "show", unit, *("-p" + p for p in PROPS)],
                          capture_output=True, text=True).stdout
    return dict(line.split("=", 1) for line in text.splitlines() if "=" in line)


def event(name, **kw):
    out["events"].append({"t_s": now(), "event": name, **kw})
    print(f"checker {now():7.3f} s  {name} {kw}", flush=True)


def finish():
    with open(os.path.join(D, "result.json.tmp"), "w") as f:
        json.dump(out, f, indent=1)
    os.replace(os.path.join(D, "result.json.tmp"), os.path.join(D, "result.json"))


def journal():
    r = subprocess.run(["journalctl", "--no-pager", "-o", "short-monotonic", "-u", SVC,
                        "-u", "rehab-hil-sim.service"], capture_output=True, text=True)
    return r.stdout + r.stderr


try:
    subprocess.run(["systemctl", "start", "systemd-journald.socket", "systemd-journald.service"],
                   check=True, timeout=30)
    subprocess.run(["systemctl", "start", "rehab-hil-sim.service"], check=True, timeout=30)
    event("sim started", **show("rehab-hil-sim.service"))
    t = time.monotonic()
    # blocks until systemd has READY=1 from the service (Type=notify) or the start failed
    r = subprocess.run(["systemctl", "start", SVC], capture_output=True, text=True, timeout=90)
    out["start_rc"] = r.returncode
    out["start_s"] = round(time.monotonic() - t, 3)
    out["start_stderr"] = r.stderr
    first = show()
    out["first"] = first
    out["socket"] = os.path.exists("/run/rehab-hil/control.sock")
    event("start returned", rc=r.returncode, **first)
    if r.returncode != 0 or first["ActiveState"] != "active":
        raise SystemExit("did not reach active")
    # hold past WatchdogSec: the pings keep the service alive (same PID, no restart)
    hold_s = float(sys.argv[1])
    end = time.monotonic() + hold_s
    changed = []
    while time.monotonic() < end:
        s = show()
        if s["MainPID"] != first["MainPID"] or s["NRestarts"] != first["NRestarts"] or s["ActiveState"] != "active":
            changed.append({"t_s": now(), **s})
        time.sleep(0.25)
    out["hold_s"] = hold_s
    out["hold_changes"] = changed
    event("held", changes=len(changed))
    pid = int(first["MainPID"])
    os.kill(pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    event("SIGSTOP", pid=pid)
    down = back = None
    limit = t_stop + float(sys.argv[2])
    while time.monotonic() < limit:
        s = show()
        if down is None and (s["ActiveState"] != "active" or s["MainPID"] != str(pid)):
            down = {"after_stop_s": round(time.monotonic() - t_stop, 3), **s}
            event("left active", **down)
        if (down is not None and s["ActiveState"] == "active" and s["MainPID"] not in ("0", str(pid))
                and int(s["NRestarts"]) > int(first["NRestarts"])):
            back = {"after_stop_s": round(time.monotonic() - t_stop, 3), **s}
            event("active again", **back)
            break
        time.sleep(0.1)
    out["down"] = down
    out["back"] = back
    out["old_pid_alive"] = os.path.exists(f"/proc/{pid}")
    out["ok"] = back is not None
finally:
    out["journal"] = journal()
    finish()
'''


def _system_python() -> str | None:
    """An interpreter of this Python's version that the unprivileged ``rehab-hil`` can run under
    ``ProtectHome=yes`` (not under /root or /home)."""
    ver = f"{sys.version_info[0]}.{sys.version_info[1]}"
    for cand in (os.path.join(sys.base_prefix, "bin", f"python{ver}"), f"/usr/bin/python{ver}"):
        real = os.path.realpath(cand)
        if os.path.exists(real) and not real.startswith(("/root/", "/home/")):
            return cand
    return None


def _drop_in(python: str, profile: str) -> str:
    """ExecStartPre/ExecStart with the same arguments as the shipped unit's, with this machine's
    interpreter and the test profile; CPUAffinity for UML's single CPU."""
    text = UNIT.read_text()
    pre = re.search(r"^ExecStartPre=-(\S+) (doctor .*)$", text, re.M)
    start = re.search(r"^ExecStart=(\S+) (run .*)$", text, re.M)
    assert pre and start, "the shipped unit's ExecStartPre/ExecStart changed shape: update this test"
    args_pre = pre.group(2).replace("/etc/rehab-hil/epos4-can0.yaml", profile)
    args_run = start.group(2).replace("/etc/rehab-hil/epos4-can0.yaml", profile) + " --lockstep"
    return (
        "# tests/test_systemd_live.py: only the paths, the config and the CPU differ from the lab PC\n"
        "[Service]\n"
        "ExecStartPre=\n"
        f"ExecStartPre=-{python} -m hil {args_pre}\n"
        "ExecStart=\n"
        f"ExecStart={python} -m hil {args_run}\n"
        "CPUAffinity=\n"
        "CPUAffinity=0\n"
    )


def _profile() -> dict:
    """config/demo-vcan.yaml, lockstep, not moving on its own (IDLE until a clinician starts)."""
    cfg = yaml.safe_load((ROOT / "config" / "demo-vcan.yaml").read_text())
    cfg["loop"]["mode"] = "lockstep"
    cfg["sim"]["lockstep"] = True
    cfg["exercise"]["autostart"] = False
    cfg["telemetry"]["record"] = False
    return cfg


def _unit_setting(key: str) -> str:
    m = re.search(rf"^{key}=(.*)$", UNIT.read_text(), re.M)
    assert m, f"{key}= missing from the shipped unit"
    return m.group(1).strip()


def _seconds(value: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(ms|s|min)?", value)
    assert m, f"cannot read the duration {value!r}"
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[m.group(2)]


def _build(d: Path, python_base: str) -> str:
    venv = d / "venv"
    subprocess.run([python_base, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=60)
    site = venv / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    # the checkout's packages (and its editable install, through their .pth files)
    (site / "rehab-hil-checkout.pth").write_text(
        f"import site; site.addsitedir({sysconfig.get_paths()['purelib']!r})\n"
    )
    py = f"{INSIDE}/venv/bin/python"
    (d / "profile.yaml").write_text(yaml.safe_dump(_profile(), sort_keys=False))
    shutil.copy(UNIT, d / "rehab-hil.service")
    shutil.copy(SYSUSERS, d / "rehab-hil.sysusers.conf")
    (d / "rehab-hil.service.d").mkdir()
    (d / "rehab-hil.service.d" / "test.conf").write_text(_drop_in(py, f"{INSIDE}/profile.yaml"))
    # the units' stdout and stderr go to the journal, as on the lab PC (the host's journald units)
    for name in ("systemd-journald.socket", "systemd-journald-dev-log.socket", "systemd-journald.service"):
        (d / name).symlink_to(f"/lib/systemd/system/{name}")
    # no udev inside UML: the device unit would never appear (vcan0 is up before systemd starts)
    (d / "sys-subsystem-net-devices-can0.device").symlink_to("/dev/null")
    (d / "rehab-hil-sim.service").write_text(
        "[Unit]\nDescription=simulated EPOS4 on vcan0 (tests/test_systemd_live.py)\n"
        "DefaultDependencies=no\n\n[Service]\n"
        f"ExecStart={py} -m hil sim-drive --config {INSIDE}/profile.yaml --lockstep\n"
        # the simulated drive stands in for hardware: on UML's one CPU it must not be starved by
        # the service's SCHED_FIFO 80 (the shipped CPUSchedulingPriority)
        "CPUSchedulingPolicy=fifo\nCPUSchedulingPriority=90\n"
    )
    (d / "checker.py").write_text(CHECKER)
    return py


def _snapshot(path: str) -> bytes | None:
    """A file's bytes, b"dir" for a directory, None when absent: did UML write to the host?"""
    p = Path(path)
    if p.is_dir():
        return b"dir"
    return p.read_bytes() if p.exists() else None


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> dict:
    if os.environ.get("UML_VCAN_INSIDE"):
        pytest.skip("already inside user-mode-linux (tools/uml-vcan.sh): UML does not nest")
    if not Path("/lib/systemd/systemd").exists():
        pytest.skip("systemd is not installed (Debian package systemd)")
    if shutil.which("linux.uml") is None and not os.environ.get("UML_VCAN_KERNEL"):
        pytest.skip("user-mode-linux is not installed (apt-get install user-mode-linux)")
    hidden = [
        q
        for q in (ROOT, Path(sys.executable).parent)
        if any(q.resolve().is_relative_to(t) for t in ("/tmp", "/var/tmp"))
    ]
    if hidden:
        pytest.skip(
            f"{hidden[0]} lies under /tmp, which the shipped unit's PrivateTmp=yes hides from the service: "
            "run this test from a checkout elsewhere"
        )
    python_base = _system_python()
    if python_base is None:
        pytest.skip("no python of this version outside a home directory for User=rehab-hil (ProtectHome=yes)")
    d = tmp_path_factory.mktemp("systemd-live")
    # the service user reads its profile and venv here; inside UML the directory is bind-mounted
    # at /run/uml-vcan/dir, so only its own mode matters (not its parents' under /tmp)
    os.chmod(d, 0o755)
    _build(d, python_base)
    wd_s = _seconds(_unit_setting("WatchdogSec"))
    restart_s = _seconds(_unit_setting("RestartSec"))
    hold_s = wd_s + 1.5
    limit_s = wd_s + restart_s + 30.0
    host_files = ("/etc/passwd", "/etc/group", "/var/lib/rehab-hil", "/var/log/rehab-hil")
    before = {f: _snapshot(f) for f in host_files}
    t = time.monotonic()
    out = subprocess.run(
        [
            str(SCRIPT),
            "--timeout",
            str(RUN_TIMEOUT_S),
            "--systemd",
            str(d),
            "--",
            sys.executable,
            f"{INSIDE}/checker.py",
            str(hold_s),
            str(limit_s),
        ],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S + 30,
        cwd=ROOT,
    )
    elapsed = time.monotonic() - t
    log = out.stdout + out.stderr
    if out.returncode == 125 and "XSAVE" in out.stderr:
        pytest.skip(
            "the UML kernel cannot run on this CPU: tools/uml-vcan.sh --install-kernel\n" + out.stderr
        )
    result = d / "result.json"
    assert result.exists(), f"no result from inside UML (rc {out.returncode}):\n{log[-6000:]}"
    data = json.loads(result.read_text())
    data.update(rc=out.returncode, log=log, elapsed_s=elapsed, wd_s=wd_s, restart_s=restart_s)
    data["host_changed"] = [f for f in host_files if _snapshot(f) != before[f]]
    return data


def test_reaches_active_after_ready(live: dict) -> None:
    """``systemctl start`` of a Type=notify unit returns once READY=1 arrived: active, with the
    service's STATUS= text (socket path and state) and its control socket there."""
    assert live["start_rc"] == 0, live["start_stderr"] + live["journal"][-4000:] + live["log"][-4000:]
    first = live["first"]
    assert first["Type"] == "notify" and first["NotifyAccess"] == "main"
    assert (first["ActiveState"], first["SubState"]) == ("active", "running")
    assert first["User"] == "rehab-hil"
    status = first["StatusText"]
    assert "control.sock" in status and "idle" in status.lower(), status
    assert live["socket"], "READY without the control socket"
    assert first["NRestarts"] == "0"


def test_watchdog_pings_keep_it_alive(live: dict) -> None:
    """Past WatchdogSec with the loop ticking: no watchdog kill, no restart, same process."""
    assert live["hold_s"] > live["wd_s"]
    assert live["hold_changes"] == [], live["hold_changes"]


def test_watchdog_restarts_a_stopped_service(live: dict) -> None:
    """SIGSTOP: the pings stop; systemd kills it after WatchdogSec (Result=watchdog) and
    Restart=on-failure brings a new process up, active again."""
    down, back = live["down"], live["back"]
    assert down is not None, live["log"][-4000:]
    assert down["Result"] == "watchdog", down
    # the last ping came at most half WatchdogSec before the stop; 2 s for polling and UML
    assert live["wd_s"] - live["wd_s"] / 2 - 0.5 <= down["after_stop_s"] <= live["wd_s"] + 2.0, down
    assert back is not None, live["log"][-4000:]
    assert back["ActiveState"] == "active" and int(back["NRestarts"]) == 1, back
    assert back["MainPID"] != live["first"]["MainPID"]
    assert "idle" in back["StatusText"].lower(), back  # restarted in IDLE: nothing moves on its own
    assert back["after_stop_s"] >= down["after_stop_s"] + live["restart_s"] - 0.5, back
    assert not live["old_pid_alive"], "the stopped process survived the watchdog"
    print(
        f"\nsystemd-live: active {live['start_s']:.1f} s after systemctl start; watchdog kill "
        f"{down['after_stop_s']:.1f} s after SIGSTOP (WatchdogSec {live['wd_s']:g} s); active again "
        f"{back['after_stop_s']:.1f} s after SIGSTOP; whole UML run {live['elapsed_s']:.1f} s"
    )


def test_whole_run_is_short_and_leaves_the_host_alone(live: dict) -> None:
    """The user, the state and log directories were made inside UML, not on this machine."""
    assert live["host_changed"] == []
    assert live["rc"] == 0, live["log"][-4000:]
    assert live["elapsed_s"] < 90, live["elapsed_s"]


def test_systemd_mode_usage_errors(tmp_path: Path) -> None:
    """--systemd needs an existing directory and UML (not --native); no boot for these."""

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(SCRIPT), *args], capture_output=True, text=True, timeout=30, cwd=ROOT)

    missing = run("--systemd", str(tmp_path / "absent"), "--", "true")
    assert missing.returncode == 2 and "no such directory" in missing.stderr
    native = run("--systemd", str(tmp_path), "--native", "--", "true")
    assert native.returncode == 2 and "--native" in native.stderr
    assert "--systemd DIR" in run("--help").stderr

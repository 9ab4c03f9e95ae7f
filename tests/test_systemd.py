"""Lab-PC set-up files: the systemd units pass ``systemd-analyze verify`` (Debian's systemd), the
networkd keys are ones the installed systemd-networkd knows, and the bring-up settings (bitrate,
restart-ms, txqueuelen) agree across the unit, the .network/.link files and tools/can0-setup.sh.

``systemd-analyze verify`` refuses a unit whose ExecStart binary does not exist. The shipped
rehab-hil.service points at the lab PC's install path (/opt/rehab-hil/.venv/bin/hil), so it is
verified as a copy with that path rewritten to the ``hil`` installed here; everything else in the
file is verified as shipped. A copy with a deliberate typo proves the check can fail.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNITS = ROOT / "config" / "systemd"
LAB_HIL = "/opt/rehab-hil/.venv/bin/hil"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze not installed (Debian package systemd)"
)


def _parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections -> [(key, value)], keeping repeated keys (ExecStart=) in order."""
    out: dict[str, list[tuple[str, str]]] = {}
    sec = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            sec = line[1:-1]
            out.setdefault(sec, [])
            continue
        key, _, value = line.partition("=")
        out[sec].append((key.strip(), value.strip()))
    return out


def _one(unit: dict[str, list[tuple[str, str]]], sec: str, key: str) -> str:
    values = [v for k, v in unit.get(sec, []) if k == key]
    assert len(values) == 1, f"[{sec}] {key}= appears {len(values)} times"
    return values[0]


def _verify(tmp: Path, *units: Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, "verify", "--man=no", *map(str, units)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp,
        check=False,
    )


def _installed_hil() -> str:
    hil = shutil.which("hil")
    beside = Path(sys.executable).parent / "hil"  # the venv's, also when it is not on PATH
    if hil is None and beside.exists():
        hil = str(beside)
    if hil is None:
        pytest.skip("the `hil` console script is not installed (pip install -e .)")
    return str(Path(hil).resolve())


def _service_copy(tmp: Path, text: str | None = None) -> Path:
    src = (UNITS / "rehab-hil.service").read_text() if text is None else text
    assert LAB_HIL in src
    dst = tmp / "rehab-hil.service"
    dst.write_text(src.replace(LAB_HIL, _installed_hil()))
    return dst


def _can0_copy(tmp: Path) -> Path:
    text = (UNITS / "rehab-hil-can0.service").read_text()
    if not Path("/usr/sbin/ip").exists():  # iproute2 elsewhere: rewrite, as for hil
        ip = shutil.which("ip")
        if ip is None:
            pytest.skip("iproute2 (`ip`) not installed")
        text = text.replace("/usr/sbin/ip", ip)
    dst = tmp / "rehab-hil-can0.service"
    dst.write_text(text)
    return dst


@needs_analyze
def test_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    r = _verify(tmp_path, _service_copy(tmp_path), _can0_copy(tmp_path))
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip() == "", f"systemd-analyze complained:\n{r.stderr}"


@needs_analyze
@pytest.mark.parametrize(
    "old,new,complaint",
    [
        ("CPUSchedulingPolicy=fifo", "CPUSchedulingPolicy=fiffo", "scheduling policy"),
        ("LimitRTPRIO=90", "LimitRTPRI=90", "Unknown key"),
        ("ExecStart=" + LAB_HIL, "ExecStart=/nonexistent/hil", "not executable"),
    ],
)
def test_verify_catches_broken_units(tmp_path: Path, old: str, new: str, complaint: str) -> None:
    text = (UNITS / "rehab-hil.service").read_text()
    assert old in text
    unit = _service_copy(tmp_path, text.replace(old, new, 1))
    r = _verify(tmp_path, unit)
    assert complaint in r.stderr


def test_service_unit_settings() -> None:
    u = _parse_unit(UNITS / "rehab-hil.service")
    svc = dict(u["Service"])
    assert svc["CPUSchedulingPolicy"] == "fifo"
    prio = int(svc["CPUSchedulingPriority"])
    assert 1 <= prio <= int(svc["LimitRTPRIO"]) <= 99
    assert svc["LimitMEMLOCK"] == "infinity"
    assert re.fullmatch(r"[0-9][0-9,\- ]*", svc["CPUAffinity"])
    assert svc["Restart"] == "on-failure" and "StartLimitBurst" in dict(u["Unit"])
    assert svc["User"] == svc["Group"] == "rehab-hil"
    assert svc["RuntimeDirectory"] == "rehab-hil" and svc["UMask"] == "0007"
    assert "XDG_RUNTIME_DIR=%t" in svc["Environment"]
    assert "RestrictRealtime" not in svc  # would forbid SCHED_FIFO
    assert _one(u, "Service", "ExecStart").startswith(LAB_HIL + " run --config ")
    sysusers = (UNITS / "rehab-hil.sysusers.conf").read_text()
    assert re.search(r"^u rehab-hil ", sysusers, re.M)


def _can0_commands() -> list[str]:
    u = _parse_unit(UNITS / "rehab-hil-can0.service")
    return [v.replace("/usr/sbin/ip", "ip") for k, v in u["Service"] if k == "ExecStart"]


def test_setup_script_matches_the_unit() -> None:
    r = subprocess.run(
        ["bash", str(ROOT / "tools" / "can0-setup.sh"), "--dry-run"],
        capture_output=True,
        text=True,
        timeout=10,
        check=True,
    )
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "ip link set can0 down"
    assert lines[1:] == _can0_commands()


def test_setup_script_refuses_bad_values() -> None:
    for args in (["--bitrate", "2000000"], ["--restart-ms", "x"], ["--bogus"]):
        r = subprocess.run(
            ["bash", str(ROOT / "tools" / "can0-setup.sh"), "--dry-run", *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
        assert r.returncode == 2 and "can0-setup:" in r.stderr


def _setting(cmds: list[str], word: str) -> str:
    for c in cmds:
        parts = c.split()
        if word in parts:
            return parts[parts.index(word) + 1]
    raise AssertionError(f"{word} not set in {cmds}")


def test_bitrate_restart_txqueuelen_agree_everywhere() -> None:
    cmds = _can0_commands()
    bitrate = int(_setting(cmds, "bitrate"))
    restart_ms = int(_setting(cmds, "restart-ms"))
    txq = int(_setting(cmds, "txqueuelen"))
    net = _parse_unit(UNITS / "80-can0.network")
    assert _one(net, "Match", "Name") == "can0"
    br = _one(net, "CAN", "BitRate")
    assert int(br.replace("M", "000000").replace("K", "000")) == bitrate
    assert _one(net, "CAN", "RestartSec") == f"{restart_ms}ms"
    link = _parse_unit(UNITS / "80-can0.link")
    assert int(_one(link, "Link", "TransmitQueueLength")) == txq
    from hil.commissioning.doctor import DoctorOptions

    assert DoctorOptions().restart_ms == restart_ms and DoctorOptions().min_txqueuelen <= txq
    cfg = ROOT / "config" / "epos4-can0.yaml"
    if cfg.exists():  # the lab profile: its bus must be what the units bring up
        from hil.config.loader import read_yaml, section

        bus = section(read_yaml(cfg), "bus")
        assert bus.get("channel") == "can0" and bus.get("bitrate_bps", 1_000_000) == bitrate


def _keys(path: Path) -> list[str]:
    return [f"{sec}.{k}" for sec, kvs in _parse_unit(path).items() for k, _ in kvs]


def _binary_knows(binary: Path, keys: list[str]) -> list[str]:
    data = binary.read_bytes()
    return [k for k in keys if k.encode() + b"\0" not in data]


def test_network_keys_known_to_installed_networkd() -> None:
    nd = Path("/usr/lib/systemd/systemd-networkd")
    if not nd.exists():
        pytest.skip("systemd-networkd not installed: cannot check the .network keys against it")
    assert _binary_knows(nd, ["CAN.BitRate"]) == []  # the probe itself works
    assert _binary_knows(nd, ["CAN.BitRat"]) == ["CAN.BitRat"]
    assert _binary_knows(nd, _keys(UNITS / "80-can0.network")) == []


def test_link_keys_known_to_installed_udevd() -> None:
    candidates = [
        Path("/usr/lib/systemd/systemd-udevd"),
        Path("/lib/systemd/systemd-udevd"),
        Path("/usr/bin/udevadm"),
    ]
    found = [p for p in candidates if p.exists()]
    if not found:
        pytest.skip(
            "systemd-udevd not installed here (container): the .link keys are checked on a full Debian only"
        )
    assert any(_binary_knows(p, _keys(UNITS / "80-can0.link")) == [] for p in found)


def test_shipped_unit_is_generated_from_the_shipped_config() -> None:
    """One source of truth: the unit's real-time lines are what the lab config asks for."""
    from drivers.base import BusConfig
    from hil.config import unitfile
    from hil.config.loader import read_yaml, section
    from hil.service.rtloop import LoopConfig

    doc = read_yaml(ROOT / "config" / "epos4-can0.yaml")
    loop = LoopConfig.from_mapping(section(doc, "loop"))
    bus = BusConfig.from_mapping(section(doc, "bus"))
    text = (UNITS / "rehab-hil.service").read_text()
    assert unitfile.compare(text, loop.realtime, bus) == []
    assert unitfile.render(text, loop.realtime, bus) == text
    svc = dict(_parse_unit(UNITS / "rehab-hil.service")["Service"])
    assert svc["CPUAffinity"] == " ".join(map(str, loop.realtime.cpus))
    assert int(svc["CPUSchedulingPriority"]) == loop.realtime.priority
    assert (svc["LimitMEMLOCK"] == "infinity") is loop.realtime.lock_memory is True


def test_documentation_link_is_installed_by_the_instructions() -> None:
    text = (UNITS / "rehab-hil.service").read_text()
    docs = [v for k, v in _parse_unit(UNITS / "rehab-hil.service")["Unit"] if k == "Documentation"]
    for doc in docs:
        if doc.startswith("file://"):
            path = doc[len("file://") :]
            assert re.search(rf"^#\s+install .*{re.escape(path)}", text, re.M), f"{path} is never installed"

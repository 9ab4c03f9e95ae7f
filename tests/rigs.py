"""What several test files share: the in-process service rig, and loading a script of tools/.

The service rig: a HilService and a simulated drive in lockstep on a bus.

The service runs in the test's thread and its tick is driven by hand, so every run is the same: in
lockstep the simulated drive answers each SYNC, and ``loop.wait_next()`` waits for that answer,
not for a deadline. The simulated drive itself comes from the ``sim_factory`` fixture, or the
``sim`` fixture (tests/conftest.py) for the usual one: in-process, lockstep, the arm resting on the
lower end stop at -0.7 rad.

- :func:`service_doc`, :func:`service_config`: the service's config for that rig, with sections
  merged over it key by key.
- :func:`open_and_start`: open the service, reset the supervisor and start the loop, without
  :meth:`HilService.run`.
- :func:`run_ticks`: drive ``n`` ticks by hand.

:func:`load_tool` imports a script of ``tools/`` (not a package) as a module, for the tests of
what it computes.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from types import ModuleType
from typing import Any

from hil.config.loader import ServiceConfig, compose_service_config
from hil.service.hilservice import HilService

TOOLS = Path(__file__).resolve().parents[1] / "tools"

#: The simulated drive's overrides for the usual rig: lockstep, the arm on the lower end stop.
RESTING_SIM: dict[str, Any] = {"lockstep": True, "theta0_rad": -0.7, "theta_min_rad": -0.7}


def service_doc(
    channel: str, tmp_path: Path, *, record: bool = True, **sections: dict[str, Any]
) -> dict[str, Any]:
    """The service config document of the rig, before validation.

    Args:
        channel: Virtual-bus channel (the ``virtual_channel`` fixture); a ``bus`` section replaces it.
        tmp_path: Where the session files go (``tmp_path / "data"``).
        record: False: no session file (``telemetry.record: false``); the ring is still filled.
        **sections: Per section, keys that replace or add to the rig's (``exercise={"repetitions": 3}``).
    """
    doc: dict[str, Any] = {
        "bus": {"interface": "virtual", "channel": channel},
        # lockstep on a shared machine: a 100 ms stall of this process must not look like a dead master
        # the rig's drive is referenced as the demo's is: homed onto the lower end stop at start-up
        "drive": {
            "driver": "cia402",
            "drive_heartbeat_timeout_s": 1.0,
            "homing_at_startup": True,
            "home_position_rad": -0.7,
        },
        "loop": {"mode": "lockstep"},
        "exercise": {"autostart": True, "amplitude_rad": 0.4, "period_s": 2.0, "centre_rad": 0.3},
        "telemetry": {"data_dir": str(tmp_path / "data")},
        "control": {"enabled": False},
        "safety": {"rom_min_rad": -0.7},  # the arm rests on the sim's lower end stop at -0.7 rad
    }
    if not record:
        doc["telemetry"]["record"] = False
    for k, v in sections.items():
        doc[k] = {**doc.get(k, {}), **v}
    return doc


def service_config(
    channel: str, tmp_path: Path, *, record: bool = True, **sections: dict[str, Any]
) -> ServiceConfig:
    """:func:`service_doc`, validated (``hil.config.loader.compose_service_config``).

    Raises:
        ConfigError: A section the loader refuses.
    """
    return compose_service_config(service_doc(channel, tmp_path, record=record, **sections), source="test")


def open_and_start(svc: HilService) -> None:
    """Open the service, reset the supervisor and start the loop: ready for :func:`run_ticks`."""
    svc.open()
    svc.sup.reset(0.0)
    svc.loop.start()


def run_ticks(svc: HilService, n: int) -> None:
    """Drive ``n`` ticks through :meth:`HilService.step` (in lockstep: each waits for the drive's answer)."""
    svc.step(n)


def load_tool(name: str) -> ModuleType:
    """Import ``tools/<name>.py`` as a module named ``name`` (not entered in ``sys.modules``)."""
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    assert spec is not None and spec.loader is not None, name
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def eds_without(path: Path, tmp: Path, *indices: int) -> Path:
    """A copy of an EDS with whole objects removed (sections and list entries)."""
    text = path.read_text()
    for index in indices:
        text = re.sub(rf"^\[{index:04X}(sub[0-9A-F]+)?\]\n(?:[^\[\n].*\n|\n)*", "", text, flags=re.M)
        text = re.sub(rf"^\d+=0x{index:04X}\n", "", text, flags=re.M)
    # renumber the object lists so that the file stays conformant
    out, n = [], 0
    for line in text.splitlines():
        if line.startswith("[") and line.endswith("Objects]"):
            n = 0
        m = re.fullmatch(r"\d+=(0x[0-9A-F]{4})", line)
        if m:
            n += 1
            line = f"{n}={m.group(1)}"
        out.append(line)
    text = "\n".join(out) + "\n"
    for section in ("MandatoryObjects", "OptionalObjects"):
        body = re.search(rf"^\[{section}\]\n((?:.*\n)*?)\n", text, re.M)
        if body:
            count = len(re.findall(r"^\d+=0x", body.group(1), re.M))
            text = text.replace(
                body.group(0), re.sub(r"SupportedObjects=\d+", f"SupportedObjects={count}", body.group(0))
            )
    dst = tmp / path.name
    dst.write_text(text)
    return dst

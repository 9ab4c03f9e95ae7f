"""The systemd unit's real-time settings, derived from the service config (one source of truth).

The service asks for its real-time treatment itself (``loop.realtime`` in the config:
SCHED_FIFO priority, CPU affinity, timer slack, mlockall; :func:`hil.service.rtloop.configure_realtime`),
and ``rehab-hil.service`` grants or imposes the same things from outside (CPUSchedulingPolicy,
CPUSchedulingPriority, LimitRTPRIO, CPUAffinity, TimerSlackNSec, LimitMEMLOCK). When the two
disagree, one of them silently wins. This module keeps them equal:

- :func:`compare` names every difference between a unit file and a config (pure; ``hil doctor
  --config C --unit-file U`` prints them as FAIL lines);
- :func:`render` rewrites a unit (the shipped ``config/systemd/rehab-hil.service`` as the
  template) so that it carries the config's values (``hil doctor --config C --print-unit``);
  ``tests/test_systemd.py`` keeps the shipped unit equal to ``render(shipped unit, shipped
  config)``.

Rules (config key -> unit key):

- ``loop.realtime.priority`` P -> ``CPUSchedulingPolicy=fifo``, ``CPUSchedulingPriority=P``,
  ``LimitRTPRIO`` >= P; ``null`` -> none of the first two.
- ``loop.realtime.cpus`` -> ``CPUAffinity`` (the same set), and the ``isolcpus=`` /
  ``nohz_full=`` / ``rcu_nocbs=`` kernel command line recommended in the unit's comments.
- ``loop.realtime.timer_slack_ns`` -> ``TimerSlackNSec``.
- ``loop.realtime.lock_memory`` true <-> ``LimitMEMLOCK=infinity`` (mlockall is only tried under
  an unlimited limit, so a limit without the request, or the request without the limit, is a
  contradiction).
- ``bus.interface``: SocketCAN, udp_multicast and virtual buses are network interfaces or
  sockets, which ``PrivateDevices=yes`` leaves alone. Every other python-can interface (pcan,
  kvaser, ixxat, gs_usb, slcan, serial, ...) opens a device node (/dev/pcan*, /dev/bus/usb/*,
  /dev/ttyACM*), which ``PrivateDevices=yes`` hides: such a config needs ``PrivateDevices=no``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.config.discovery import shipped_unit

SHIPPED_UNIT = shipped_unit("rehab-hil.service")
"""The shipped unit (the template for :func:`render`)."""

INSTALLED_UNIT = Path("/etc/systemd/system/rehab-hil.service")
"""Where the commissioning checklist (docs/lab/commissioning.md) installs it; ``hil doctor`` checks it when it exists."""

NO_DEVICE_NODE_INTERFACES = ("socketcan", "socketcand", "udp_multicast", "virtual")
"""python-can interfaces that need no device node (network interfaces and sockets)."""

_ISOL_RE = re.compile(r"isolcpus=(\S+) nohz_full=(\S+) rcu_nocbs=(\S+?)(?=[\s)]|$)")


@dataclass(frozen=True)
class Difference:
    """One disagreement between the unit file and the config.

    Attributes:
        unit_key: The unit's key (``CPUAffinity``) or ``isolcpus`` for the comment.
        unit_value: Its value in the unit ("" when absent).
        config_key: The config key it must agree with.
        config_value: The config's value, as text.
        fix: What to change.
    """

    unit_key: str
    unit_value: str
    config_key: str
    config_value: str
    fix: str

    def text(self) -> str:
        """One line for the report."""
        if self.unit_key == "isolcpus":
            return f"unit comment recommends `{self.unit_value}` but config {self.config_key} = {self.config_value}"
        shown = self.unit_value if self.unit_value else "(absent)"
        return f"unit {self.unit_key}={shown} but config {self.config_key} = {self.config_value}"


def parse_service(text: str) -> dict[str, str]:
    """The ``[Service]`` section's keys (the last value wins, as in systemd; comments skipped)."""
    out: dict[str, str] = {}
    sec = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            sec = line[1:-1]
            continue
        if sec == "Service" and "=" in line:
            key, _, value = line.partition("=")
            out[key.strip()] = value.strip()
    return out


def parse_cpu_set(text: str, *, separators: str = r"[\s,]+") -> set[int]:
    """``"1 2"``, ``"1,2"``, ``"0-3"`` -> a set of CPU indices; ``""`` gives an empty set.

    Args:
        text: The CPU list.
        separators: Regular expression between the items: white space or commas (systemd's
            ``CPUAffinity=``); ``","`` for the kernel's lists (``/sys/devices/system/cpu/isolated``).

    Raises:
        ValueError: Not a CPU list.
    """
    cpus: set[int] = set()
    for part in re.split(separators, text.strip()):
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            cpus.update(range(int(a), int(b) + 1))
        else:
            cpus.add(int(part))
    return cpus


def _cpu_text(cpus: Any) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def needs_device_nodes(interface: str) -> bool:
    """True if the python-can interface opens a device node (hidden by PrivateDevices=yes)."""
    return interface not in NO_DEVICE_NODE_INTERFACES


def compare(unit_text: str, realtime: Any, bus: Any = None) -> list[Difference]:
    """Every difference between a unit file's real-time settings and the config (pure).

    Args:
        unit_text: The unit file's text.
        realtime: :class:`hil.config.loop.RealtimeConfig` (``loop.realtime``).
        bus: :class:`drivers.base.BusConfig`, or None to skip the PrivateDevices rule.

    Returns:
        The differences, empty when the two agree.
    """
    svc = parse_service(unit_text)
    out: list[Difference] = []
    prio = realtime.priority
    policy = svc.get("CPUSchedulingPolicy", "")
    uprio = svc.get("CPUSchedulingPriority", "")
    if prio is None:
        if policy in ("fifo", "rr"):
            out.append(
                Difference(
                    "CPUSchedulingPolicy",
                    policy,
                    "loop.realtime.priority",
                    "null",
                    "remove CPUSchedulingPolicy/CPUSchedulingPriority, or set loop.realtime.priority",
                )
            )
    else:
        if policy != "fifo":
            out.append(
                Difference(
                    "CPUSchedulingPolicy",
                    policy,
                    "loop.realtime.priority",
                    str(prio),
                    "CPUSchedulingPolicy=fifo",
                )
            )
        if uprio != str(prio):
            out.append(
                Difference(
                    "CPUSchedulingPriority",
                    uprio,
                    "loop.realtime.priority",
                    str(prio),
                    f"CPUSchedulingPriority={prio} (or change loop.realtime.priority)",
                )
            )
        rtprio = svc.get("LimitRTPRIO", "")
        try:
            rt_ok = rtprio == "infinity" or int(rtprio) >= prio
        except ValueError:
            rt_ok = False
        if not rt_ok:
            out.append(
                Difference(
                    "LimitRTPRIO",
                    rtprio,
                    "loop.realtime.priority",
                    str(prio),
                    f"LimitRTPRIO={max(prio, 1)} or more: the loop cannot raise itself above it",
                )
            )
    cpus = realtime.cpus
    affinity = svc.get("CPUAffinity", "")
    try:
        ucpus = parse_cpu_set(affinity) if affinity else None
    except ValueError:
        ucpus = {-1}
    want = set(cpus) if cpus is not None else None
    if ucpus != want:
        out.append(
            Difference(
                "CPUAffinity",
                affinity,
                "loop.realtime.cpus",
                "null" if cpus is None else f"[{', '.join(map(str, cpus))}]",
                f"CPUAffinity={' '.join(map(str, sorted(want)))}" if want else "remove CPUAffinity",
            )
        )
    for m in _ISOL_RE.finditer(unit_text):
        try:
            sets = [parse_cpu_set(g) for g in m.groups()]
        except ValueError:
            sets = [{-1}]
        if want is None or any(s != want for s in sets):
            out.append(
                Difference(
                    "isolcpus",
                    m.group(0),
                    "loop.realtime.cpus",
                    "null" if cpus is None else f"[{', '.join(map(str, cpus))}]",
                    "recommend isolcpus/nohz_full/rcu_nocbs for the loop's CPUs in the unit's comment",
                )
            )
            break
    slack = realtime.timer_slack_ns
    uslack = svc.get("TimerSlackNSec", "")
    if (slack is None and uslack) or (slack is not None and uslack != str(slack)):
        out.append(
            Difference(
                "TimerSlackNSec",
                uslack,
                "loop.realtime.timer_slack_ns",
                str(slack).replace("None", "null"),
                f"TimerSlackNSec={slack}" if slack is not None else "remove TimerSlackNSec",
            )
        )
    memlock = svc.get("LimitMEMLOCK", "")
    if bool(realtime.lock_memory) != (memlock == "infinity"):
        out.append(
            Difference(
                "LimitMEMLOCK",
                memlock,
                "loop.realtime.lock_memory",
                "true" if realtime.lock_memory else "false",
                "LimitMEMLOCK=infinity with lock_memory: true (mlockall needs it); neither without",
            )
        )
    if (
        bus is not None
        and needs_device_nodes(bus.interface)
        and svc.get("PrivateDevices", "no") in ("yes", "true", "1")
    ):
        out.append(
            Difference(
                "PrivateDevices",
                svc["PrivateDevices"],
                "bus.interface",
                bus.interface,
                f"PrivateDevices=no: the {bus.interface} adapter is a device node that PrivateDevices "
                "hides (restrict it with DevicePolicy=closed and DeviceAllow=<node> rw)",
            )
        )
    return out


def _set_key(lines: list[str], key: str, value: str | None, after: str) -> list[str]:
    """Set ``key=value`` in [Service] (replacing, or inserting after ``after``), or remove it."""
    idx = [
        i
        for i, ln in enumerate(lines)
        if ln.split("=", 1)[0].strip() == key and not ln.lstrip().startswith("#")
    ]
    if value is None:
        return [ln for i, ln in enumerate(lines) if i not in idx]
    if idx:
        lines[idx[0]] = f"{key}={value}"
        return [ln for i, ln in enumerate(lines) if i not in idx[1:]]
    anchor = [i for i, ln in enumerate(lines) if ln.split("=", 1)[0].strip() == after]
    at = anchor[0] + 1 if anchor else next(i for i, ln in enumerate(lines) if ln.strip() == "[Service]") + 1
    return lines[:at] + [f"{key}={value}"] + lines[at:]


def render(template_text: str, realtime: Any, bus: Any = None) -> str:
    """The unit ``template_text`` with the config's real-time (and device) settings written in.

    Everything else in the template is kept byte for byte, so ``render(unit, config) == unit``
    exactly when :func:`compare` finds no difference.

    Args:
        template_text: A unit file (the shipped ``rehab-hil.service``).
        realtime: :class:`hil.config.loop.RealtimeConfig`.
        bus: :class:`drivers.base.BusConfig`, or None to leave PrivateDevices alone.
    """
    trailing = template_text.endswith("\n")
    lines = template_text.splitlines()
    prio = realtime.priority
    lines = _set_key(lines, "CPUSchedulingPolicy", "fifo" if prio is not None else None, "Environment")
    lines = _set_key(
        lines, "CPUSchedulingPriority", str(prio) if prio is not None else None, "CPUSchedulingPolicy"
    )
    if prio is not None:
        svc = parse_service("\n".join(lines))
        try:
            rt_ok = svc.get("LimitRTPRIO") == "infinity" or int(svc.get("LimitRTPRIO", "0")) >= prio
        except ValueError:
            rt_ok = False
        if not rt_ok:
            lines = _set_key(lines, "LimitRTPRIO", str(min(99, prio + 10)), "CPUSchedulingResetOnFork")
    lines = _set_key(lines, "LimitMEMLOCK", "infinity" if realtime.lock_memory else None, "LimitRTPRIO")
    cpus = realtime.cpus
    lines = _set_key(
        lines, "CPUAffinity", " ".join(map(str, sorted(cpus))) if cpus is not None else None, "LimitMEMLOCK"
    )
    slack = realtime.timer_slack_ns
    lines = _set_key(lines, "TimerSlackNSec", str(slack) if slack is not None else None, "CPUAffinity")
    if bus is not None:
        svc = parse_service("\n".join(lines))
        if needs_device_nodes(bus.interface) and svc.get("PrivateDevices", "no") in ("yes", "true", "1"):
            lines = _set_key(lines, "PrivateDevices", "no", "PrivateTmp")
    text = "\n".join(lines)
    if cpus is not None:
        cl = _cpu_text(cpus)
        text = _ISOL_RE.sub(f"isolcpus={cl} nohz_full={cl} rcu_nocbs={cl}", text)
    return text + ("\n" if trailing else "")


__all__ = [
    "Difference",
    "INSTALLED_UNIT",
    "SHIPPED_UNIT",
    "compare",
    "needs_device_nodes",
    "parse_cpu_set",
    "parse_service",
    "render",
]

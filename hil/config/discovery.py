"""Where a config file comes from: the shipped profiles, and the lab's own files.

The profiles, patient examples and systemd/networkd units ship inside the package
(``hil/profiles``, the top-level ``config/`` folder in a checkout) and are found through
:mod:`importlib.resources`, so ``hil demo`` works after a plain ``pip install`` from any directory.

A command that takes ``--config`` resolves it with :func:`resolve_config`, first match wins:

1. ``--config PATH``: that file; or, when no such file exists, a shipped profile by name
   (``demo``, ``demo.yaml`` or ``config/demo.yaml``);
2. ``$REHAB_HIL_CONFIG``: a path (or a shipped profile's name);
3. ``/etc/rehab-hil/config.yaml``: the lab PC's system-wide file;
4. ``$XDG_CONFIG_HOME/rehab-hil/config.yaml`` (``~/.config/rehab-hil/config.yaml``): a user's;
5. the command's own default profile, where it has one (``demo`` for ``hil demo``); a command
   without one (``hil run``) fails with the list of places it looked.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from hil.errors import ConfigError

ENV_VAR = "REHAB_HIL_CONFIG"
"""Environment variable naming the config file (a path or a shipped profile's name)."""

SYSTEM_CONFIG = Path("/etc/rehab-hil/config.yaml")
"""The lab PC's system-wide config (install a copy of a shipped profile here)."""

CONFIG_FILE_NAME = "config.yaml"


def shipped_dir() -> Path:
    """The folder of the shipped profiles (``hil/profiles`` in the installed package)."""
    return Path(str(resources.files("hil").joinpath("profiles")))


def user_config() -> Path:
    """``$XDG_CONFIG_HOME/rehab-hil/config.yaml``, ``~/.config/...`` when the variable is unset."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "rehab-hil" / CONFIG_FILE_NAME


def shipped_profiles() -> dict[str, Path]:
    """Every shipped YAML file by name (``demo``, ``patients/paper``), sorted."""
    root = shipped_dir()
    out: dict[str, Path] = {}
    for p in sorted(root.rglob("*.yaml")):
        out[p.relative_to(root).with_suffix("").as_posix()] = p
    return out


def shipped_unit(name: str = "rehab-hil.service") -> Path:
    """A shipped systemd/networkd file (``config/systemd/NAME``)."""
    return shipped_dir() / "systemd" / name


def shipped_profile(name: str) -> Path | None:
    """The shipped file a name means (``demo``, ``demo.yaml``, ``config/demo.yaml``), or None."""
    n = name.strip()
    if n.startswith("config/"):
        n = n[len("config/") :]
    if n.endswith(".yaml"):
        n = n[: -len(".yaml")]
    return shipped_profiles().get(n)


def _one(value: str, what: str) -> Path:
    p = Path(value).expanduser()
    if p.exists():
        return p
    shipped = shipped_profile(value)
    if shipped is not None:
        return shipped
    names = ", ".join(n for n in shipped_profiles() if "/" not in n)
    raise ConfigError(
        f"{what} {value!r}: file not found, and no shipped profile has that name (shipped: {names})"
    )


def resolve_config(arg: str | os.PathLike[str] | None, *, default_profile: str | None = None) -> Path:
    """The config file a command uses (the search order is in this module's docstring).

    Args:
        arg: The ``--config`` value, or None.
        default_profile: The shipped profile used when nothing else names a file.

    Raises:
        ConfigError: A named file or profile does not exist, or nothing was found and the command
            has no default; the message lists the places searched.
    """
    if arg is not None and str(arg) != "":
        return _one(str(arg), "--config")
    env = os.environ.get(ENV_VAR)
    if env:
        return _one(env, f"${ENV_VAR}")
    for candidate in (SYSTEM_CONFIG, user_config()):
        if candidate.is_file():
            return candidate
    if default_profile is not None:
        p = shipped_profile(default_profile)
        if p is None:  # a packaging error, not a user's
            raise ConfigError(f"the shipped profile {default_profile!r} is missing from {shipped_dir()}")
        return p
    raise ConfigError(
        "no config file: give --config PATH (or a shipped profile: `hil config list`), or set "
        f"${ENV_VAR}, or install one as {SYSTEM_CONFIG} or {user_config()}"
    )


__all__ = [
    "ENV_VAR",
    "SYSTEM_CONFIG",
    "resolve_config",
    "shipped_dir",
    "shipped_profile",
    "shipped_profiles",
    "shipped_unit",
    "user_config",
]

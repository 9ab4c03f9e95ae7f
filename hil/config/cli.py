"""``hil config``: the shipped profiles, and which file a command would use.

    hil config list            every shipped profile and patient example, with its first comment
    hil config show NAME       print one (to copy: hil config show epos4-can0 > /etc/rehab-hil/config.yaml)
    hil config which           the file `hil run` would read now, and why
    hil config schema [-o F]   the JSON Schema of a config file (for an editor's YAML language server)

Exit codes: 0 done; 1 no such profile, or no config found (``which``); 2 bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys

from hil.config import discovery


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil config``."""
    sub = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    sub.add_parser("list", help="list the shipped profiles and patient examples")
    show = sub.add_parser("show", help="print a shipped profile (to copy and edit)")
    show.add_argument("name", help="profile name, as `hil config list` prints it (e.g. epos4-can0)")
    which = sub.add_parser("which", help="the config file a command would read, and why")
    which.add_argument("--config", default=None, help="as given to the command")
    from hil.config import schema_cli

    schema_cli.add_arguments(sub.add_parser("schema", help="the JSON Schema of a config file, for editors"))


def _summary(path: os.PathLike[str]) -> str:
    """The profile's first comment line (what it is for)."""
    with open(path, encoding="utf-8") as f:
        for line in f:
            s = line.strip()
            if s.startswith("#"):
                return s.lstrip("#").strip()
            if s:
                break
    return ""


def run(args: argparse.Namespace) -> int:
    """Run ``hil config ACTION``."""
    if args.config_command == "list":
        profiles = discovery.shipped_profiles()
        width = max(len(n) for n in profiles)
        for name, path in profiles.items():
            print(f"{name:<{width}}  {_summary(path)}")
        print(f"\n(shipped in {discovery.shipped_dir()}; `hil config show NAME` prints one)")
        return 0
    if args.config_command == "schema":
        from hil.config import schema_cli

        return schema_cli.run(args)
    if args.config_command == "show":
        shown = discovery.shipped_profile(args.name)
        if shown is None:
            names = ", ".join(discovery.shipped_profiles())
            print(f"hil config: no shipped profile {args.name!r} (shipped: {names})", file=sys.stderr)
            return 1
        sys.stdout.write(shown.read_text(encoding="utf-8"))
        return 0
    # which
    from hil.errors import ConfigError

    try:
        path = discovery.resolve_config(args.config)
    except ConfigError as err:
        print(f"hil config: {err}", file=sys.stderr)
        return 1
    if args.config:
        why = "--config"
    elif os.environ.get(discovery.ENV_VAR):
        why = f"${discovery.ENV_VAR}"
    else:
        why = "found at the system/user location"
    print(f"{path}  ({why})")
    return 0


__all__ = ["add_arguments", "run"]

"""``hil config schema``: the JSON Schema of a service config file, for editors.

The integrator's ``hil config`` group (hil/config/cli.py) calls :func:`add_arguments` and
:func:`run` for its ``schema`` subcommand; until then ``python -m hil.config.schema_cli`` does the
same. A YAML language server picks the schema up from the first line of a profile::

    # yaml-language-server: $schema=../config.schema.json

The schema is generated from the same models that type-check every section when a config is
loaded (:mod:`hil.config.typed`), so it cannot drift from what the loader accepts.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.config.typed import service_schema


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil config schema``."""
    parser.add_argument(
        "-o", "--output", type=Path, default=None, help="write the schema to this file (default: stdout)"
    )


def schema_text() -> str:
    """The JSON Schema as text (sorted keys, so that a diff shows what changed)."""
    return json.dumps(service_schema(), indent=2, sort_keys=True) + "\n"


def run(args: argparse.Namespace) -> int:
    """Print (or write) the schema; exit code 0."""
    text = schema_text()
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text, encoding="utf-8")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.config.schema_cli``."""
    parser = argparse.ArgumentParser(prog="hil config schema", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

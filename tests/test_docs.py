"""The docs site: it builds in strict mode (a broken link or anchor fails), the references
generated from the code are current and complete, and the README points at what exists."""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

#: Pages other branches write; the README links them before they land (checked once they exist).
PENDING_PAGES: set[str] = set()  # pages the README may link before they exist (none now)


def _gen_docs() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gen_docs", ROOT / "tools" / "gen_docs.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_site_builds_in_strict_mode(tmp_path: Path) -> None:
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs-material is not installed (the docs extra: pip install '.[docs]')")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "-f",
            str(ROOT / "mkdocs.yml"),
            "-d",
            str(tmp_path / "site"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env=dict(os.environ, NO_MKDOCS_2_WARNING="1"),
        check=False,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    assert (tmp_path / "site" / "lab" / "commissioning" / "index.html").exists()
    assert (tmp_path / "site" / "reference" / "cli" / "index.html").exists()


def test_strict_build_catches_a_broken_link(tmp_path: Path) -> None:
    """The check can fail: a copy of the site with one dead link does not build."""
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs-material is not installed (the docs extra: pip install '.[docs]')")
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# x\n\n[gone](missing.md)\n")
    cfg = tmp_path / "mkdocs.yml"
    cfg.write_text("site_name: t\ntheme: {name: material}\nnav: [index.md]\n")
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(cfg), "-d", str(tmp_path / "site")],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, NO_MKDOCS_2_WARNING="1"),
        check=False,
    )
    assert r.returncode != 0 and "missing.md" in r.stderr


def test_generated_references_are_current() -> None:
    gen = _gen_docs()
    for path, make in gen.PAGES.items():
        assert path.read_text(encoding="utf-8") == make(), (
            f"{path.relative_to(ROOT)} is not current: run python tools/gen_docs.py"
        )


def test_generated_references_do_not_depend_on_the_machine(monkeypatch: pytest.MonkeyPatch) -> None:
    """A non-root user's socket path (CI) gives the same pages as root's."""
    from hil.dashboard import client as dash_client
    from hil.service import control_client

    other = Path("/tmp/rehab-hil-4242/control.sock")
    monkeypatch.setattr(control_client, "default_socket_path", lambda: other)
    monkeypatch.setattr(dash_client, "default_socket_path", lambda: other)
    gen = _gen_docs()
    assert gen.CLI_PAGE.read_text(encoding="utf-8") == gen.cli_page()


def _sections(text: str) -> dict[str, str]:
    """`hil ...` heading -> its section's text."""
    out: dict[str, str] = {}
    parts = re.split(r"^#+ `(hil[^`]*)`.*$", text, flags=re.M)
    for name, body in zip(parts[1::2], parts[2::2], strict=True):
        out[name] = body
    return out


def test_every_cli_option_is_in_the_reference() -> None:
    from hil import cli

    sections = _sections((DOCS / "reference" / "cli.md").read_text(encoding="utf-8"))
    gen = _gen_docs()
    for path, parser in gen._walk(cli.build_full_parser(), ("hil",))[1:]:
        name = " ".join(path)
        assert name in sections, f"{name} has no section in docs/reference/cli.md"
        body = sections[name]
        for action in parser._actions:
            if action.help == argparse.SUPPRESS or isinstance(action, argparse._SubParsersAction):
                continue
            for opt in action.option_strings:
                assert f"`{opt}`" in body, f"{name}: {opt} missing from the CLI reference"
        if len(path) == 2:
            for code in cli.EXIT_CODES[path[1]]:
                assert f"| {code} |" in body, f"{name}: exit code {code} missing"


def test_protocol_reference_has_every_command_and_event() -> None:
    from hil.service import protocol as proto

    text = (DOCS / "reference" / "protocol.md").read_text(encoding="utf-8")
    assert f"Protocol version **{proto.PROTOCOL_VERSION}**" in text
    for name in proto.COMMANDS:
        assert f"{{#cmd-{name}}}" in text, name
    for kind in proto.EVENTS:
        assert f"{{#event-{kind}}}" in text, kind


def _example(schema: dict) -> dict:
    """The smallest valid command the schema describes: every required argument at its minimum."""
    args_schema = schema["properties"]["args"]
    args = {}
    for name, p in args_schema["properties"].items():
        if name not in args_schema.get("required", []) and "minProperties" not in args_schema:
            continue
        if p["type"] == "number":
            args[name] = float(p.get("minimum", 0.0))
        elif p["type"] == "integer":
            args[name] = int(p.get("minimum", 0))
        if "minProperties" in args_schema and args:
            break
    return {"id": 7, "cmd": schema["properties"]["cmd"]["const"], "args": args}


def test_command_schemas_agree_with_the_validator() -> None:
    from hil.errors import CommandRejected
    from hil.service import protocol as proto

    for name, spec in proto.COMMANDS.items():
        schema = proto.command_schema(spec)
        if any(a.kind == "str" and a.required for a in spec.args):
            continue  # strings have rules of their own (patient ID, note): their own tests
        cmd = proto.parse_command(_example(schema))
        assert cmd.name == name
        for arg, p in schema["properties"]["args"]["properties"].items():
            if "maximum" in p:
                too_big = p["maximum"] + (1 if p["type"] == "integer" else 1e-3)
                with pytest.raises(CommandRejected):
                    proto.parse_command({"id": 1, "cmd": name, "args": {arg: too_big}})


def test_events_the_service_sends_match_their_schema() -> None:
    """The supervisor's transition events carry exactly the fields the reference names."""
    from hil.service import protocol as proto

    ev = proto.transition_event("idle", "enabling", "asked", 1.0)
    fields = {f.name for f in proto.EVENTS["transition"][1]}
    assert set(ev) - {"type", "kind"} <= fields


def test_no_reference_to_documents_that_do_not_exist() -> None:
    gone = re.compile(r"INTERFACES\.md|DESIGN\.md|STYLE\.md|owner G\b|\bE[0-9]'s\b")
    hits = []
    for top in ("hil", "drivers", "tools", "tests"):
        for path in (ROOT / top).rglob("*.py"):
            if path.name == "test_docs.py":
                continue
            for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                if gone.search(line):
                    hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert hits == [], "\n".join(hits)


def test_readme_is_short_and_its_links_exist() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) < 200, "the README is the front page; the detail goes to docs/"
    assert re.search(r"^tools/test\.sh\b", text, re.M), "CI calls the README's test command, tools/test.sh"
    assert re.search(r"^tools/demo\.sh\b", text, re.M)
    assert "pip install" in text and "hil demo" in text
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" in target:
            continue
        if target in PENDING_PAGES and not (ROOT / target).exists():
            continue
        assert (ROOT / target).exists(), f"README links {target}, which does not exist"


def test_the_unit_points_at_the_commissioning_page() -> None:
    unit = (ROOT / "config" / "systemd" / "rehab-hil.service").read_text(encoding="utf-8")
    m = re.search(r"install -D -m 0644 (\S+) /opt/rehab-hil/commissioning\.md", unit)
    assert m and (ROOT / m.group(1)).exists()

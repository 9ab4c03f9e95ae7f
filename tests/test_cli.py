"""The ``hil`` command as a lab engineer scripts it: exit codes in every ``--help``, the common
options after the subcommand, one ``--json``/``-o`` convention, ``hil status`` and ``hil estop``
against a running service, shell completion generated from the argparse tree, and plain log
lines under journald."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from rigs import service_config

from hil import cli
from hil.completion import bash_script, walk, zsh_script
from hil.service.hilservice import HilService

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tree() -> argparse.ArgumentParser:
    return cli.build_full_parser()


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def test_every_command_lists_its_exit_codes(tree: argparse.ArgumentParser) -> None:
    subs = _subparsers(tree)
    assert set(subs) == set(cli.COMMANDS)
    for name, p in subs.items():
        text = p.format_help()
        assert "exit codes:" in text, name
        for code in cli.EXIT_CODES[name]:
            assert f"  {code} " in text, (name, code)
        assert "  2 " in text and "  130 " in text, name


def test_common_options_after_the_subcommand(tree: argparse.ArgumentParser) -> None:
    for name, p in _subparsers(tree).items():
        opts = p._option_string_actions
        assert "-v" in opts, name
        if name in cli.CONFIG_CLIENTS or name in (
            "run",
            "demo",
            "doctor",
            "calibrate",
            "sim-drive",
            "patients",
        ):
            assert "--config" in opts, name
        if name in cli.DATA_DIR_COMMANDS:
            assert "--data-dir" in opts, name
        if "--json" in opts:
            assert "-o" in opts, name
        for nested in _subparsers(p).values():
            assert "-v" in nested._option_string_actions, name


def test_verbose_counts_before_and_after() -> None:
    parser, _ = cli._build_parser(["config", "list"])
    a = parser.parse_args(["-v", "config", "list"])
    assert a.verbose + getattr(a, "sub_verbose", 0) == 1
    a = parser.parse_args(["-v", "config", "-v", "list", "-v"])
    assert a.verbose + getattr(a, "sub_verbose", 0) >= 2


def test_data_dir_on_patients_and_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.patients.store import PatientStore

    data = tmp_path / "data"
    PatientStore(data / "patients").record_session(
        "P0101",
        j_h_kgm2=0.03,
        g_h_nm=2.6,
        var_j_h=1e-6,
        var_g_h=4e-4,
        started_at=1.8e9,
        ended_at=1.8e9 + 600.0,
        session_file="s.rhs",
        estimator="rls",
    )
    assert cli.main(["patients", "--json", "--data-dir", str(data)]) == 0
    assert json.loads(capsys.readouterr().out)["patients"] == ["P0101"]
    assert os.environ.get(cli.DATA_DIR_ENV) is None  # set only while the command ran
    out = tmp_path / "p.json"
    assert cli.main(["patients", "--data-dir", str(data), "-o", str(out)]) == 0
    assert capsys.readouterr().out == ""
    assert json.loads(out.read_text())["patients"] == ["P0101"]
    # export's default source is the data directory's sessions/
    assert cli.main(["export", "--dataset", str(tmp_path / "ds"), "--data-dir", str(data)]) == 1
    assert str(data / "sessions") in capsys.readouterr().err


def test_run_and_demo_keep_the_deprecated_json_path(tmp_path: Path) -> None:
    from hil.service.service_cli import add_json_arguments, json_destination

    p = argparse.ArgumentParser()
    add_json_arguments(p, "x")
    assert json_destination(p.parse_args(["--json"]), "run") == (None, True)
    f = tmp_path / "s.json"
    assert json_destination(p.parse_args(["-o", str(f)]), "run") == (f, False)
    assert json_destination(p.parse_args(["--json", str(f)]), "run") == (f, False)  # deprecated alias
    with pytest.raises(Exception, match="does not exist"):
        json_destination(p.parse_args(["-o", str(tmp_path / "no" / "x.json")]), "run")


def test_status_and_estop_against_a_running_service(
    sim: Any, virtual_channel: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sock = tmp_path / "run" / "control.sock"
    sock.parent.mkdir(mode=0o700)
    cfg = service_config(
        virtual_channel,
        tmp_path,
        record=False,
        control={"enabled": True, "socket_path": str(sock)},
        exercise={"autostart": False},
    )
    svc = HilService(cfg, duration_s=30.0, install_signal_handlers=False)
    svc.open()
    t = threading.Thread(target=svc.run, daemon=True)
    t.start()
    try:
        assert cli.main(["status", "--socket", str(sock)]) == 0
        text = capsys.readouterr().out
        assert text.startswith("state ") and "angle" in text and "loop" in text
        assert cli.main(["status", "--json", "--socket", str(sock)]) == 0
        snap = json.loads(capsys.readouterr().out)
        assert snap["state"] not in ("fault", "estop") and "exercise" in snap
        out = tmp_path / "status.json"
        assert cli.main(["status", "--socket", str(sock), "-o", str(out)]) == 0
        assert json.loads(out.read_text())["state"] == snap["state"]
        # the protocol on connect: the first line is the hello, with the version and the schemas
        import socket as _socket

        from hil.service import protocol as proto
        from hil.service.control_client import ControlClient

        raw = _socket.socket(_socket.AF_UNIX, _socket.SOCK_STREAM)
        raw.settimeout(5.0)
        raw.connect(str(sock))
        buf = b""
        while b"\n" not in buf:
            buf += raw.recv(65536)
        raw.close()
        hello = json.loads(buf.split(b"\n", 1)[0])
        assert hello["kind"] == "hello" and hello["protocol_version"] == proto.PROTOCOL_VERSION
        assert set(hello["commands"]) == set(proto.COMMANDS) and set(hello["events"]) == set(proto.EVENTS)
        with ControlClient(sock, timeout_s=5.0) as c:
            described = c.request("describe")["data"]
            assert c.hello is not None and c.hello["commands"] == described["commands"]
        assert cli.main(["estop", "--socket", str(sock)]) == 0
        assert "e-stop accepted" in capsys.readouterr().out
        assert cli.main(["status", "--socket", str(sock), "--json"]) == 3  # in ESTOP now
        assert json.loads(capsys.readouterr().out)["state"] == "estop"
    finally:
        svc.loop.request_stop()
        svc._done = True
        t.join(15.0)
        svc.close()


def test_status_and_estop_without_a_service(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gone = str(tmp_path / "none.sock")
    assert cli.main(["status", "--socket", gone, "--timeout", "0.5"]) == 1
    assert "no rehab-hil service" in capsys.readouterr().err
    assert cli.main(["estop", "--socket", gone, "--timeout", "0.5"]) == 1
    assert "NOT STOPPED" in capsys.readouterr().err


def test_status_takes_the_socket_from_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "c.yaml"
    wanted = tmp_path / "elsewhere.sock"
    cfg.write_text(f"control:\n  socket_path: {wanted}\n")
    assert cli.main(["status", "--config", str(cfg), "--timeout", "0.2"]) == 1
    assert str(wanted) in capsys.readouterr().err


def _complete(script: Path, *words: str) -> list[str]:
    bash = shutil.which("bash")
    assert bash is not None
    quoted = " ".join(f"'{w}'" for w in words)
    prog = (
        f"source '{script}'; COMP_WORDS=({quoted}); COMP_CWORD=$((${{#COMP_WORDS[@]}}-1)); _hil; "
        'printf "%s\\n" "${COMPREPLY[@]}"'
    )
    r = subprocess.run([bash, "--norc", "-c", prog], capture_output=True, text=True, timeout=20, check=True)
    return [w for w in r.stdout.splitlines() if w]


def test_bash_completion_from_the_tree(tree: argparse.ArgumentParser, tmp_path: Path) -> None:
    script = tmp_path / "hil.bash"
    script.write_text(bash_script(tree))
    assert set(_complete(script, "hil", "")) == set(cli.COMMANDS)
    assert _complete(script, "hil", "sta") == ["status"]
    assert _complete(script, "hil", "config", "") == ["list", "show", "which", "schema"]
    assert _complete(script, "hil", "dashboard", "--view", "") == ["clinician", "engineer"]
    assert _complete(script, "hil", "export", "--to", "") == ["parquet", "csv", "mcap"]
    opts = _complete(script, "hil", "-v", "run", "--")
    assert {"--config", "--json", "--lockstep", "--data-dir", "--duration"} <= set(opts)
    (tmp_path / "myconf.yaml").write_text("")
    files = _complete(script, "hil", "run", "--config", str(tmp_path / "myc"))
    assert files == [str(tmp_path / "myconf.yaml")]
    # every option of every command is in the tables
    for node in walk(tree):
        for opt in node.options:
            assert opt in script.read_text(), (node.path, opt)


def test_completion_command_and_zsh(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "hil", "completion", "bash"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert "complete -o filenames -F _hil hil" in r.stdout
    z = zsh_script(cli.build_full_parser())
    assert z.startswith("#compdef hil") and "bashcompinit" in z
    zsh = shutil.which("zsh")
    if zsh:
        path = tmp_path / "_hil"
        path.write_text(z)
        subprocess.run([zsh, "-n", str(path)], check=True, timeout=20)


def test_plain_log_lines_under_journald(tmp_path: Path) -> None:
    err = tmp_path / "stderr"
    prog = "import logging; from hil import cli; logging.basicConfig(format=cli.log_format()); logging.warning('hello')"
    with err.open("w") as f:
        st = os.fstat(f.fileno())
        env = dict(os.environ, JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
        subprocess.run([sys.executable, "-c", prog], stderr=f, env=env, check=True, timeout=60)
    assert err.read_text() == "WARNING root: hello\n"
    with err.open("w") as f:
        env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
        subprocess.run([sys.executable, "-c", prog], stderr=f, env=env, check=True, timeout=60)
    line = err.read_text()
    assert line.endswith("WARNING root: hello\n") and line[:2] == "20"  # a timestamp first


@pytest.mark.multiprocess
def test_demo_json_goes_to_stdout_alone(tmp_path: Path) -> None:
    """`hil demo --json`: stdout is the JSON and nothing else (the progress and table go to stderr)."""
    import random

    env = dict(os.environ, CAN_CONFIG=json.dumps({"port": random.randrange(20000, 60000)}))
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil",
            "demo",
            "--lockstep",
            "--duration",
            "2",
            "--json",
            "--data-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=tmp_path,
        env=env,
        check=False,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["final_state"] == "idle" and "kalman_iv" in out["estimates"]
    # --data-dir reached the service process: its session file is under it
    assert Path(out["session_file"]).resolve().is_relative_to(tmp_path.resolve())

"""Which config file a command reads: --config, $REHAB_HIL_CONFIG, /etc, XDG, the default profile."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.cli import main
from hil.config import discovery
from hil.errors import ConfigError


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    monkeypatch.delenv(discovery.ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(discovery, "SYSTEM_CONFIG", tmp_path / "etc" / "config.yaml")
    return tmp_path


def _write(p: Path) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("loop: {}\n", encoding="utf-8")
    return p


def test_every_shipped_profile_and_patient_example_is_found_by_name():
    names = discovery.shipped_profiles()
    for n in ("demo", "demo-vcan", "epos4-can0", "drive-generic-cia402", "calibrate-sim", "patients/paper"):
        assert n in names and names[n].is_file()
    assert discovery.shipped_profile("config/epos4-can0.yaml") == names["epos4-can0"]
    assert discovery.shipped_profile("demo.yaml") == names["demo"]
    assert discovery.shipped_unit().name == "rehab-hil.service" and discovery.shipped_unit().is_file()


def test_the_search_order_first_match_wins(clean_env: Path, monkeypatch: pytest.MonkeyPatch):
    tmp = clean_env
    assert discovery.resolve_config(None, default_profile="demo") == discovery.shipped_profile("demo")
    with pytest.raises(ConfigError, match="no config file"):
        discovery.resolve_config(None)
    user = _write(tmp / "xdg" / "rehab-hil" / "config.yaml")
    assert discovery.resolve_config(None, default_profile="demo") == user
    system = _write(tmp / "etc" / "config.yaml")
    assert discovery.resolve_config(None) == system
    env = _write(tmp / "env.yaml")
    monkeypatch.setenv(discovery.ENV_VAR, str(env))
    assert discovery.resolve_config(None) == env
    explicit = _write(tmp / "explicit.yaml")
    assert discovery.resolve_config(str(explicit)) == explicit
    monkeypatch.setenv(discovery.ENV_VAR, "epos4-can0")  # a shipped name works in the variable too
    assert discovery.resolve_config(None) == discovery.shipped_profile("epos4-can0")


def test_a_bad_name_lists_what_is_shipped(clean_env: Path, monkeypatch: pytest.MonkeyPatch):
    with pytest.raises(ConfigError, match=r"'nope'.*file not found.*epos4-can0"):
        discovery.resolve_config("nope")
    monkeypatch.setenv(discovery.ENV_VAR, "/missing/file.yaml")
    with pytest.raises(ConfigError, match=r"\$REHAB_HIL_CONFIG"):
        discovery.resolve_config(None)


def test_hil_config_list_show_and_which(clean_env: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["config", "list"]) == 0
    out = capsys.readouterr().out
    assert "epos4-can0" in out and "REAL maxon EPOS4" in out
    assert main(["config", "show", "epos4-can0"]) == 0
    assert capsys.readouterr().out == discovery.shipped_profile("epos4-can0").read_text()  # type: ignore[union-attr]
    assert main(["config", "show", "nope"]) == 1
    assert "no shipped profile 'nope'" in capsys.readouterr().err
    assert main(["config", "which"]) == 1
    assert "no config file" in capsys.readouterr().err
    assert main(["config", "which", "--config", "demo"]) == 0
    assert "demo.yaml" in capsys.readouterr().out

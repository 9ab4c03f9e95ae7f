"""The tick's stage objects and what they own: the named record columns, the one hold-off."""

from __future__ import annotations

import pytest

from hil.errors import ConfigError
from hil.service.report import REPORT_FIELDS
from hil.service.telemetry.layout import INTERACTION_FIELDS, Field, RecordLayout, default_fields
from hil.service.tick.holdoff import Holdoff
from hil.service.tick.record import RecordColumns

NAMES = ("rls", "kalman_pc")


def _fields() -> tuple[Field, ...]:
    return default_fields(NAMES, (*REPORT_FIELDS, *INTERACTION_FIELDS))


def test_record_columns_name_every_field_of_the_layout() -> None:
    layout = RecordLayout(_fields())
    cols = RecordColumns(layout, NAMES)
    assert cols.theta_rad == layout.index("theta_rad")
    assert cols.yielded == layout.index("yielded")
    assert cols.est[1] == tuple(
        layout.index(f"kalman_pc.{q}") for q in ("j_h_kgm2", "g_h_nm", "var_j_h", "var_g_h")
    )
    filled = {getattr(cols, n) for n in RecordColumns.__slots__ if n != "est"}
    filled |= {i for e in cols.est for i in e}
    assert filled == set(range(layout.n))  # every column written, none twice


def test_a_field_the_record_stage_does_not_fill_fails_at_construction() -> None:
    layout = RecordLayout((*_fields(), Field("new_thing_nm", "Nm", "nobody writes it")))
    with pytest.raises(ConfigError, match="new_thing_nm"):
        RecordColumns(layout, NAMES)


def test_a_column_the_layout_lacks_fails_at_construction() -> None:
    layout = RecordLayout(tuple(f for f in _fields() if f.name != "rep_done"))
    with pytest.raises(ConfigError, match="rep_done"):
        RecordColumns(layout, NAMES)
    with pytest.raises(ConfigError, match="other"):
        RecordColumns(RecordLayout(_fields()), (*NAMES, "other"))


def test_holdoff_pauses_from_the_event_and_a_later_event_replaces_it() -> None:
    h = Holdoff(0.03)
    assert not h.active(0.0)
    h.hold(1.0)
    assert h.active(1.0) and h.active(1.029) and not h.active(1.03)
    h.hold(1.01)
    assert h.until_s == pytest.approx(1.04) and h.active(1.035)


def test_the_stages_never_import_the_service_is_a_contract() -> None:
    import tomllib
    from pathlib import Path

    doc = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
    contracts = doc["tool"]["importlinter"]["contracts"]
    assert any(
        c["type"] == "forbidden"
        and c["source_modules"] == ["hil.service.tick"]
        and "hil.service.hilservice" in c["forbidden_modules"]
        and not c.get("allow_indirect_imports", False)
        for c in contracts
    )


def test_leaving_enabling_starts_the_estimators_warm_up() -> None:
    from hil.service.safety import SupervisorState as S
    from hil.service.tick.estimation import Estimate

    est = Estimate(
        sup=None,
        ia=None,
        filt=None,
        estimators=(),
        holdoff=Holdoff(0.03),
        reference=None,  # type: ignore[arg-type]
        warmup_s=0.5,
        track_gate_rad=0.1,
        reg_ref=False,
    )
    est.on_state_change(S.IDLE, S.ENABLING, 1.0)
    assert est.enabled_t_s == float("-inf")
    est.on_state_change(S.ENABLING, S.HOLDING, 2.0)
    assert est.enabled_t_s == 2.0

"""What the stage functions still read and write of the service, as a Protocol.

The stages never import the service (an import-linter contract in pyproject.toml): a stage that
is still a function ``stage(svc, frame)`` types ``svc`` as :class:`ServiceView`, the list of the
service's attributes it touches. The list is the coupling that is left; a stage turned into an
object that owns its state (like :class:`hil.service.tick.record.Record` and
:class:`hil.service.tick.holdoff.Holdoff`) takes its names off it. :class:`HilService
<hil.service.hilservice.HilService>` satisfies it structurally.
"""

from __future__ import annotations

from typing import Any, Protocol

from hil.service.rtloop import RtLoop
from hil.service.safety import DriveRequest, Reason, Supervisor, SupervisorState
from hil.service.tick.holdoff import Holdoff

__all__ = ["ServiceView"]


class ServiceView(Protocol):
    """The service as the stage functions see it (SI units; see HilService for each attribute)."""

    # -- collaborators, built once (the drive and the control server by open())
    drive: Any
    control: Any
    stalls: Any
    loop: RtLoop
    sup: Supervisor
    filter: Any
    rtob: Any
    runner: Any
    interaction: Any
    holdoff: Holdoff
    # -- configuration, fixed at construction
    dt_s: float
    lockstep: bool
    duration_s: float | None
    _hb_pause_s: float
    _inv_dt: float
    _jitter_ns: int
    _lockstep_timeout_s: float
    _max_step_s: float
    _period_ns: int
    _presence_rule: str
    _presence_timeout_s: float
    _reg_vdiff: bool
    _vel_drive: bool
    # -- what survives the tick, read by the snapshot and the cold paths
    t_s: float
    theta_rad: float
    dtheta_rad_s: float
    ddtheta_rad_s2: float
    current_a: float
    y_nm: float
    fresh: bool
    feedback_age_s: float
    rom_achieved_min_rad: float
    rom_achieved_max_rad: float
    tpdo_missing: int
    poll_timeouts: int
    poll_errors: int
    irregular_samples: int
    irregular_syncs: int
    tick_errors: int
    last_error: str
    _autostart_pending: bool
    _control_dead: bool
    _done: bool
    _dtheta_prev: float
    _first_sample: bool
    _fresh_t_s: float
    _have_meas: bool
    _last_sample: int
    _lockstep_misses: int
    _prev_state: SupervisorState
    _rom_sample: bool
    _sample_dt_s: float
    _sample_t_s: float
    _signals: int
    _stall_ticks: int
    _stop_requested: bool
    _stop_t_s: float
    _sync_ns: list[int]
    _t0_ns: int
    _theta_meas: float
    _wait_ns: int

    # -- owned by a stage object, read through the service
    @property
    def torque_nm(self) -> float: ...

    # -- the cold paths the stages call (a transition, a command, a fault)
    def request_stop(self, reason: Reason = Reason.SHUTDOWN) -> None: ...
    def _handle_command(self, cmd: Any, t: float) -> None: ...
    def _handle_stop_request(self, t: float) -> None: ...
    def _on_control_dead(self, t: float) -> None: ...
    def presence_armed(self) -> bool: ...
    def brake_refusal_text(self, r: Reason) -> str: ...
    def presence_missing(self, now_s: float) -> bool: ...
    def _on_presence_lost(self, t: float, silent_s: float) -> None: ...
    def _on_state_change(self, frm: SupervisorState, to: SupervisorState, t: float, theta: float) -> None: ...
    def _perform_request(self, req: DriveRequest, theta: float) -> None: ...

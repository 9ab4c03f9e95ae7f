"""The service tick as explicit stages, run in this order by :meth:`HilService._tick
<hil.service.hilservice.HilService._tick>`, every period::

    drive_state.clock            the tick's time on the deadline grid, the exercise clock's step
    drive_state.drive_state      TPDOs -> DriveState (SI)  [lockstep: SYNC first, a bounded wait]
    observer.state_filter        theta from the encoder angle (the last measured one when stale)
    observer.observer            dtheta, ddtheta, current, RTOB y_k (eqs 6-9), cos theta
    estimation.estimate          W = [J_H, m_H g r_H] from x = [ddtheta, cos theta], y_k
    estimation.feedforward       trust gate + ramp on the feeding estimator -> tau_ff_h
    supervise.supervise          watchdogs, state machine, its drive requests, state changes
    reference.reference          hold / exercise (time-warped) / plausibility move / lowering
    reference.pid_torque         PID -> torque; supervisor.limit, the one place limits apply
    command.command_out          RPDO (+ SYNC in real time, with the SYNC-interval check)
    record.Record.update         one telemetry record into the ring (no I/O)
    commands.control             a few control commands answered (rare; may allocate), the
                                 autostart while pending, the end of the run

A stage is either an object with ``__slots__`` that the service builds once with its
collaborators and that owns what it keeps across ticks (``record.Record``, with its named
``RecordColumns``), or a function ``stage(svc, frame)`` that still keeps its state on the service,
which it sees through the :class:`~hil.service.tick.view.ServiceView` Protocol: the stages never
import the service (an import-linter contract). The estimators' hold-off has one owner,
:class:`~hil.service.tick.holdoff.Holdoff`, given to the three stages that start it. Hot methods
and functions are marked ``@realtime`` (hil/core/hotpath.py): the hot-loop rules (no allocation,
no blocking, no logging or formatting) are checked on their code by tests/test_hotpath.py. The
stages exchange this tick's values through one preallocated
:class:`~hil.service.tick.frame.TickFrame` (slots only). Cold paths (a transition, a command, a
fault) are methods of the service that the stages call.
"""

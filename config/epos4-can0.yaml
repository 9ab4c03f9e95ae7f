# rehab-hil: a REAL maxon EPOS4 50/15 on SocketCAN can0 (the lab PC). Every key explained.
# Run:   hil doctor --config config/epos4-can0.yaml      (read-only checks first)
#        hil run --config config/epos4-can0.yaml         (the service; SIGTERM stops it in order)
# Precedence: built-in defaults < this file < command line (--socket, --duration, --lockstep).
# Every section rejects unknown keys; a bad value stops `hil run` before the drive is touched,
# with an error naming this file, the key and the allowed range.
# The numbers below are the paper's robot (Table II) and MUST be replaced by your robot's
# commissioning results (`hil calibrate`): a 1 % error in j_kgm2 moves the estimated J_H by ~3 %.

bus:
  interface: socketcan           # python-can interface: socketcan | udp_multicast | virtual
  channel: can0                  # the CAN netdev (bring it up with tools/can0-setup.sh, 1 Mbit/s)
  bitrate_bps: 1000000           # nominal bitrate; python-can does not set it on socketcan, hil doctor checks it
  # port: 43113                  # udp_multicast only: UDP port (buses on one machine are apart only by port)

drive:
  driver: cia402                 # drivers.BACKENDS name: the CiA 402 CST (mode 10) driver
  node_id: 1                     # the EPOS4's CANopen node id (DIP switches / 0x2000)
  master_node_id: 127            # our heartbeat's node id; the drive's consumer heartbeat 0x1016 watches it
  profile: epos4                 # drive profile: epos4 (0x30D1:02 mA, 0x6076 in uNm) | generic (any CiA 402 EDS; docs/lab/can.md)
  # dcf_path: /path/to/your-drive.dcf   # object dictionary; default: the profile's (the shipped EPOS4 50/15 DCF)
  gear_ratio: 26.0               # motor turns per joint turn (sign = direction); the DCF's gear says 26:1
  counts_per_motor_rev: null     # null: read 0x3000:05 (3200 for a 800-pulse MILE encoder x 4)
  expected_vendor_id: 0x000000FB # 0x1018:01 must match (maxon), else start-up refuses; null: the DCF's VendorNumber
  expected_product_code: 0x65520000  # 0x1018:02 must match (EPOS4 50/15); null: the DCF's; any: any maxon product
  current_actual_object: null    # null: the profile's (EPOS4: 0x30D1:02 current actual value, mA)
  velocity_unit: null            # null: 0x60A9 (the EPOS4 default: motor rpm)
  master_heartbeat_period_s: 0.01    # our heartbeat, sent from the tick (a hung loop stops it)
  drive_heartbeat_timeout_s: 0.05    # 0x1016:01: the drive quick-stops 50 ms (5 heartbeats) after ours stops;
                                     # a dead service's last command acts that long (fault matrix: master_killed)
  drive_producer_heartbeat_s: 0.1    # 0x1017: the drive's own heartbeat
  abort_connection_option: 3     # 0x6007 on heartbeat loss: 3 = quick stop (1 fault, 2 disable voltage drop the arm)
  quick_stop_option: 6           # 0x605A: ramp down on 0x6085, then STAY in QUICK STOP ACTIVE holding the arm
  allow_coasting_quick_stop: false   # must be true to allow quick_stop_option 0 (coast: the arm falls)
  quick_stop_deceleration: 4000  # 0x6085 in rpm/s (motor): 16.1 rad/s^2 at the joint (x 2 pi / 60 / 26), 2.1 Nm
                                 # (0.77 A) of inertia torque on top of gravity; the demo's 16 rad/s^2 at gear 26.
                                 # 2000 (8.1 rad/s^2) let a quick stop from the peak descending speed run
                                 # 0.15 rad, over the fault matrix's 0.1 rad (docs/safety-evidence.md); the EPOS4
                                 # default 10000 (40 rad/s^2, 5.4 Nm) needs more current than any exercise
                                 # (docs/hazards.md, H4)
  max_current_a: 4.0             # written to 0x3001:02 (A, motor; generic: 0x6073); the drive's own hard limit:
                                 # it also bounds the drive's quick stop and fault reaction. Set it near the
                                 # service's clamp for the exercises in use (the fault matrix sets it to that)
  max_torque_nm: null            # driver-side clamp on target + offset (Nm, joint); null: from the drive
  tpdo_timeout_s: 0.005          # poll() reports a missing sample after this (the supervisor decides)
  sdo_timeout_s: 0.5             # per SDO request at start-up
  nmt_on_shutdown: pre_operational   # NMT state left at exit (SDO stays available)
  vendor: epos4                  # EMCY text table (null: the profile's)
  bus_error_limit_per_s: 20      # receive errors (undecodable frames) tolerated per second; above: bus unhealthy -> FAULT
  reference: homing              # the MILE encoder is incremental: no enable until the drive reports homing
                                 # attained (0x6041 bit 12 in mode 6); it keeps that while powered, loses it on a
                                 # reboot (docs/commissioning-homing.md). absolute: only with an absolute encoder
  homing_at_startup: false       # true: home at start-up (the arm MOVES to the end stop): set home_position_rad first
  homing_method: -4              # 0x6098: -4 current threshold onto the lower end stop | -3 upper | 37 actual position
  home_position_rad: null        # 0x30B0: the joint angle of that end stop, measured once (rad; required for homing)
  homing_speed_rad_s: 0.1        # 0x6099:01/02 at the joint
  homing_acceleration_rad_s2: 1.0    # 0x609A
  homing_current_threshold_a: 1.5    # 0x30B2: the current that marks the stop (bounded by max_current_a)
  homing_move_distance_rad: 0.0  # 0x30B1: move this far off the stop before setting the home position
  homing_timeout_s: 30.0
  position_limit_min_rad: null   # 0x607D:01 (joint rad); null: safety.rom_min_rad - rom_margin_rad / 2
  position_limit_max_rad: null   # 0x607D:02; null: safety.rom_max_rad + rom_margin_rad / 2 (inside the service's ROM fault)
  max_speed_rad_s: null          # 0x6080 / 0x607F (joint rad/s); null: safety.max_velocity_rad_s
  following_error_window_rad: null   # 0x6065 (joint rad); null: safety.rom_margin_rad
  estop_category: null           # the hardware e-stop on the drive's STO: 0 cuts torque at once (refused without a
                                 # holding brake: the arm would fall), 1 quick stop then STO; null: not wired
  duplicate_frame_limit: 3       # frames no single producer could send (2 producers of a COB-ID) per second before FAULT

robot:                           # NOMINAL robot at the joint (commissioning: hil calibrate)
  j_kgm2: 0.1                    # J_M + J_R (kg m^2) = J_n of the paper
  k_t_nm_per_a: 2.8014           # joint torque per motor ampere (Nm/A) = the DCF's 0x3001:05 motor torque
                                 # constant 0.107746 Nm/A x its 0x3003 gear 26:1 (gear losses: hil calibrate)
  b_nms_per_rad: 0.3925          # viscous friction B (Nm s/rad)
  f_s_nm: 0.2966                 # Coulomb friction F_S (Nm)
  g_r_nm: 0.981                  # robot gravity m_R g r_R (Nm): always compensated (not the "support")
  anatomical_zero_rad: -1.5708   # the joint angle at the elbow's FULL EXTENSION (rad): every angle a clinician
                                 # reads is flexion = theta - this (0 = straight arm). -pi/2: upper arm vertical.
                                 # Commission with a goniometer (docs/clinician.md, "the anatomical zero")

loop:
  period_s: 0.001                # tick period (s): 1 kHz as in Table II
  mode: realtime                 # realtime (we send SYNC on our clock) | lockstep (simulated drive only)
  spin_s: 0.0002                 # sleep until 200 us before each deadline, then spin
  late_threshold_s: null         # a tick starting later than this is missed; null = half a period
  realtime:                      # the ONE source of rehab-hil.service's CPUScheduling*/CPUAffinity/TimerSlackNSec/
                                 # LimitMEMLOCK: `hil doctor --config C --print-unit` writes them into the unit,
                                 # `hil doctor --config C --unit-file U` names every difference (tests keep them equal)
    priority: 80                 # SCHED_FIFO priority (rehab-hil.service grants it; reported once if not)
    cpus: [2]                    # pin the loop to CPU 2, isolated (isolcpus=2); CPUs 0-1 for the rest of the system
    timer_slack_ns: 1            # prctl(PR_SET_TIMERSLACK): 50 us default -> 1 ns
    lock_memory: true            # mlockall (the unit's LimitMEMLOCK=infinity allows it): no page fault in the tick

state_filter:                    # theta (PID P term, cos theta) from the encoder; also ddtheta for telemetry
  kind: pseudo_diff              # pseudo_diff | kalman_ca | kalman_ca_ss (Kalman velocity in the D term is unstable with these gains)
  g_vel_rad_s: 500.0             # velocity pseudo-differentiator cut-off (rad/s)
  g_acc_rad_s: 200.0             # acceleration pseudo-differentiator cut-off (rad/s)

controller:                      # PID -> acceleration reference (Fig. 6); gains in 1/s^2, 1/s^3, 1/s
  kp: 11200.0                    # Table II; with the drive's velocity in the D term: zeta ~ 0.44 (hil.core.stability)
  ki: 0.0
  kd: 630.0
  integral_limit: 100.0          # clamp of the integral's contribution (rad/s^2)

rtob:                            # reaction torque observer (eqs 6-9)
  g_rec_rad_s: 200.0             # observer cut-off (Table II)
  friction_compensation: true    # subtract B dtheta + F_S sign(dtheta)
  gravity_removal: filtered      # filtered (phase-consistent) | direct (literal eq 9)
  friction_velocity: midpoint    # midpoint | tick

estimators:
  run: [rls, adaline, rls_pc, kalman_pc, kalman_iv]   # side by side; each has its telemetry columns
  j_h0_kgm2: 0.065               # W(0) for a new patient: Winter forearm + hand, 70 kg, 1.70 m
  g_h0_nm: 2.557
  warmup_s: 0.2                  # estimators start 0.2 s after the drive is enabled
  regressor: velocity_difference # acceleration regressor: velocity_difference | state_filter (measured) | reference (docs/research/estimation.md)
  max_sample_jitter: 0.3         # a SYNC interval off by > 30 % of the period is an irregular sample ...
  gap_holdoff_s: 0.03            # ... after which the estimators pause 30 ms (the RTOB forgets it)
  params:                        # per-estimator constructor parameters (Table II defaults)
    rls: {lam: 0.9998, delta: 100000.0}

exercise:                        # the passive range-of-motion exercise
  amplitude_rad: 0.4             # peak amplitude (rad)
  period_s: 2.0                  # one repetition (s)
  centre_rad: 0.3                # centre angle (rad; 0 = forearm horizontal, + = flexion)
  ramp_s: 1.0                    # amplitude ramp in/out (s) and the blend from the hold angle
  repetitions: 20
  pause_ramp_s: 0.5              # pause/stop slow the exercise to rest over this (s)
  autostart: false               # the clinician starts it (dashboard / control socket)
  kind: passive_rom              # or identification: a multi-sine in the same range for the inertia estimate (docs/research/estimation.md)

feedforward:                     # human gravity support; the thresholds decide when it is trustworthy
  enabled: true
  estimator: best                # which estimator feeds it (best = hil.core.estimators.BEST_ESTIMATOR)
  support_level: 0.0             # start with no support; the clinician raises it (0..1)
  ramp_s: 1.0                    # gate and support-level ramps (s for the full range)
  excitation_window_s: 2.0       # time constant of the excitation measure (s)
  min_excitation: 0.05           # smallest eigenvalue of E[x x^T], x = [ddtheta, cos theta]
  max_rel_std_g_h: 0.03          # acquire: std(g_h)/g_h <= 3 %
  max_rel_std_j_h: 0.25          # acquire: std(J_h)/J_h <= 25 %
  release_factor: 3.0            # lose trust above 3 x these
  stable_window_s: 1.0           # stability window (s)
  max_drift_rel: 0.02            # g_h spread over the window <= 2 %
  max_drift_rel_j_h: 0.10        # J_h spread over the window <= 10 %
  g_h_min_nm: 0.2                # plausible m_H g r_H range (Nm)
  g_h_max_nm: 20.0
  j_h_min_kgm2: 0.0              # plausible J_H range (kg m^2)
  j_h_max_kgm2: 0.5

safety:                          # checked in one place, the supervisor (hil/service/safety.py)
  rom_min_rad: -0.6              # lowest commanded angle (rad); also where STOPPING lowers the arm
  rom_max_rad: 1.3               # highest commanded angle (rad)
  rom_margin_rad: 0.15           # measured angle beyond the ROM by more -> FAULT
  max_velocity_rad_s: 2.8        # |velocity| above -> FAULT; a plan not below it is refused. Under the fault
                                 # matrix's 3.0 rad/s ceiling (docs/hazards.md); the identification plan: 2.5
  max_torque_nm: 12.0            # clamp on |target + offset| (Nm, joint)
  max_current_a: 4.0             # clamp on the current reference (A); torque limit = min(12, 4 x 2.8014); the
                                 # clamp in use is lower: current_envelope_margin x the exercise's need
  current_envelope_margin: 1.25  # clamp = this x what the planned exercise needs from the robot + patient
                                 # prior model (hil.service.safety.exercise_current_need_a; docs/hazards.md, H4)
  holding_brake: false           # a holding brake is fitted on the drive's brake output (it engages whenever
                                 # the power stage is off). Without one, an encoder or overcurrent fault
                                 # switches the power off and the arm FALLS: the messages say so
  fault_current_a: 5.0           # |measured current| above this for fault_current_s -> FAULT (14 Nm at the joint)
  fault_current_s: 0.05
  max_ff_nm: 8.0                 # clamp on the gravity offset (Nm)
  max_ff_rate_nm_s: 20.0         # slew limit on the offset (Nm/s)
  max_tracking_error_rad: 0.25   # |reference - angle| above -> FAULT
  tpdo_timeout_s: 0.05           # no sample for 50 ms -> FAULT (the watchdog period)
  max_overrun_streak: 100        # consecutive missed deadlines -> FAULT
  enable_timeout_s: 2.0          # drive not enabled within -> FAULT
  enable_ramp_s: 0.5             # gravity offset ramp-in after enabling (s)
  stop_ramp_s: 1.0               # command ramp-out when stopping (s)
  rest_rad: null                 # where STOPPING lowers the arm before releasing it; null = rom_min_rad
  stop_speed_rad_s: 0.5          # mean lowering speed (rad/s)
  stop_timeout_s: 10.0           # lowering longer -> ramp out where the arm is
  disable_timeout_s: 1.0         # drive not disabled after the ramp-out -> FAULT
  on_estimator_divergence: stop  # fault | stop | warn when the feed-forward's estimator diverges
  # -- feedback and command health (docs/lab/safety.md, "Arm safety on faults and operator actions") --
  stale_feedback_s: 0.01         # a tick without a fresh sample holds (gravity at the last measured angle,
                                 # PID torque decaying); none for this long (from the SYNC that asked) -> FAULT
  max_feedback_lag_s: 0.01       # SYNCs unanswered x period above this -> FAULT (late feedback)
  latency_lag_s: 0.005           # sustained late feedback: latency_samples fresh samples in a row, each with
  latency_samples: 10            #   the SYNC-to-TPDO lag >= this -> FAULT (a 20 ms latency: caught in ~30 ms)
  max_current_slew_a_s: 1000.0   # slew limit on the total current command (A/s; ~4x the noise of a normal exercise)
  osc_current_a: 2.0             # a reversal of the PID current from above +2 A to below -2 A (or back) ...
  osc_window_s: 0.5              # ... osc_max_reversals times within this window -> FAULT (oscillation)
  osc_max_reversals: 8
  saturation_fault_s: 0.1        # total current command at its clamp this long without a break -> FAULT
  # -- plausibility of the drive's direction and scale at every enable (hil/service/plausibility.py) --
  plausibility_check: true       # no exercise starts before it passes
  plausibility_lift_rad: 0.1     # test move toward the middle of the ROM (lifts the arm off its end stop)
  plausibility_window_s: 0.2     # hold window the hold torque is averaged over
  plausibility_ratio_min: 0.62   # accepted hold-torque / model-gravity ratio (correct drives: 0.70-1.09 for
  plausibility_ratio_max: 1.25   #   the paper and Winter 55-90 kg patients; k_t x2: <= 0.54, x0.5: >= 1.42)
  plausibility_motion_tol: 0.2   # position change vs the drive's own velocity, relative (counts per revolution)
  plausibility_min_cos: 0.3      # |cos theta| below: gravity says nothing, the start is refused (quick stop)
  plausibility_max_error_rad: 0.06  # the arm does not follow the test move -> FAULT (quick stop)

telemetry:
  data_dir: null                 # sessions in <data_dir>/sessions, patients in <data_dir>/patients; null = ~/.local/share/rehab-hil
  session_file: null             # null: a new time-stamped file per run
  record: true
  ring_capacity: 8192            # per-tick records buffered for the writer (8 s at 1 kHz)
  chunk_records: 250             # chunk size; a crash loses at most the last chunk (0.25 s)
  chunk_period_s: 0.25
  fsync: true
  can_trace: null                # e.g. /var/lib/rehab-hil/trace.blf: raw bus by python-can's can.logger in its own process (.asc/.blf/.log; never overwritten)
  min_free_s: 3600               # a run without --duration needs room for this much recording (~1.04 GB/h at 1 kHz) or is refused

control:                         # the clinician's dashboard connects here (never over the network)
  enabled: true
  socket_path: null              # null: root -> /run/rehab-hil/control.sock, else a private $XDG_RUNTIME_DIR, else /tmp/rehab-hil-$UID
  mode: "0660"                   # owner + group; never world-accessible
  group: null                    # e.g. rehab-clinic: the group allowed to connect
  max_clients: 32                # beyond: only a reserved e-stop slot
  max_clients_per_process: 4     # connections one client process may hold
  reserved_estop_slots: 4        # extra connections that accept only estop and get_status
  max_commands_per_s: 50.0       # per client (estop is never limited)
  max_read_bytes_per_s: 65536    # per client; beyond, it is not read until its second is over

service:
  patient_id: null               # start a session at start-up (seeds the estimators from the patient's history)
  lockstep_timeout_s: 0.5        # lockstep only: wait for the TPDOs at most this long
  shutdown_timeout_s: 8.0        # SIGTERM: lowering + ramp-out must end within this, else the drive is quick-stopped
  snapshot_rate_hz: 50.0         # the highest snapshot rate the control socket serves a client (1-50 Hz)
  seed_prior_rel_std: 0.05       # a known patient: prior sd = max(last session, 5 % of the value) (kalman_pc)
  velocity_source: drive         # drive (0x606C, no lag) | filter: velocity for the D term and the RTOB
  gil_switch_interval_s: 0.0002  # sys.setswitchinterval while the loop runs

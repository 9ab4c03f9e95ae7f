# rehab-hil demo profile: the simulated EPOS4 drive and the service as separate processes on the
# embedded default bus (udp_multicast on loopback, no kernel CAN needed). `hil demo` uses this file
# when no --config is given; `hil run --config config/demo.yaml` runs the service alone against a
# `hil sim-drive --config config/demo.yaml` started elsewhere.
# Every section and key is optional unless marked; config/epos4-can0.yaml documents each key.

bus:
  interface: udp_multicast
  channel: 239.74.163.2          # multicast group (loopback); tests use a random group each
  bitrate_bps: 1000000
  # port: 43113                  # UDP port; unset, `hil demo` picks a private one (groups on one port hear each other)

drive:                           # required
  driver: cia402
  node_id: 1
  gear_ratio: 13.0               # the simulated robot: 13 x 0.1077 Nm/A = 1.40 Nm/A (Table II k_tn)
  counts_per_motor_rev: 3200     # EPOS4 DCF 0x3000:05
  master_heartbeat_period_s: 0.02
  drive_heartbeat_timeout_s: 0.25 # the drive quick-stops 0.25 s after the service dies (VM stalls reach 90 ms)
  quick_stop_deceleration: 2000  # 0x6085 (motor rpm/s): 16 rad/s^2 at the joint, inside the exercise's current
                                 #   envelope (the EPOS4 default 10000 is 80 rad/s^2: docs/hazards.md, H4)
  max_current_a: 4.2             # 0x3001:02, the drive's own limit (its quick stop too): the service's clamp
                                 #   for this exercise, 1.25 x 3.32 A (hil.service.safety.exercise_current_need_a)
  reference: homing               # an incremental encoder: enable only once the drive reports homing attained
  homing_at_startup: true        # home at start-up if the drive is not referenced (docs/commissioning-homing.md)
  homing_method: -4              # 0x6098: current threshold, negative speed: onto the lower end stop
  home_position_rad: -0.7        # 0x30B0: the lower end stop's angle (sim.theta_min_rad)
  homing_speed_rad_s: 0.1        # 0x6099:01/02
  homing_current_threshold_a: 1.5  # 0x30B2: 2.1 Nm against the stop marks it

robot:                           # NOMINAL robot = the sim's actual robot (Table II)
  j_kgm2: 0.1
  k_t_nm_per_a: 1.4
  b_nms_per_rad: 0.3925
  f_s_nm: 0.2966
  g_r_nm: 0.981

loop:
  period_s: 0.001                # 1 kHz (Table II)
  mode: realtime                 # or lockstep (`--lockstep` on the command line)
  spin_s: 0.0002
  realtime:
    timer_slack_ns: 1
    priority: 50                 # SCHED_FIFO where permitted (reported once where not)

state_filter:
  kind: pseudo_diff              # g s/(s+g) twice; position for the PID, ddtheta for telemetry
  g_vel_rad_s: 500.0
  g_acc_rad_s: 200.0

controller:                      # Table II gains; stable with the drive's velocity (docs/research/simulator.md)
  kp: 11200.0
  ki: 0.0
  kd: 630.0

rtob:
  g_rec_rad_s: 200.0             # Table II
  friction_compensation: true
  gravity_removal: filtered

estimators:
  run: [rls, adaline, rls_pc, kalman_pc, kalman_iv]
  j_h0_kgm2: 0.065               # W(0): an anthropometric forearm (Winter, 70 kg, 1.70 m)
  g_h0_nm: 2.557
  warmup_s: 0.2
  regressor: velocity_difference  # measured; kalman_iv (best) is consistent on it (docs/research/estimation.md)

exercise:
  amplitude_rad: 0.4
  period_s: 2.0
  centre_rad: 0.3
  ramp_s: 1.0
  repetitions: 20
  pause_ramp_s: 0.5
  autostart: true                # the demo starts moving as soon as the drive answers

feedforward:
  enabled: true
  estimator: best
  support_level: 1.0

safety:
  rom_min_rad: -0.7               # includes the arm's rest on the lower end stop (sim.theta_min_rad)
  rom_max_rad: 1.3
  tpdo_timeout_s: 0.15            # no sample for 150 ms -> FAULT (this shared 2-core VM stalls up to ~90 ms)
  stale_feedback_s: 0.03          # hold on the last measured angle, then FAULT (default 0.01; this VM's samples
  max_feedback_lag_s: 0.03        #   come 10-50 ms late under load without any fault: docs/lab/safety.md)
  latency_lag_s: 0.012            # sustained lag: 10 samples in a row each >= 12 ms behind -> FAULT. This VM's
  latency_samples: 10             #   drive runs up to ~9 ms behind for stretches; an injected 20 ms is caught in ~40 ms
  holding_brake: true             # the simulated motor has a holding brake (sim.holding_brake_torque_nm)
  max_overrun_streak: 200

telemetry:
  record: true                   # session file under ~/.local/share/rehab-hil/sessions

control:
  enabled: true                  # socket at $XDG_RUNTIME_DIR/rehab-hil/control.sock (or --socket)

service:
  velocity_source: drive

sim:                             # only `hil sim-drive` / `hil demo` read this section
  holding_brake_torque_nm: 5.2   # a holding brake: 0.4 Nm at the motor x 13; engaged whenever the power stage is off
  lockstep: false
  period_s: 0.001
  theta0_rad: -0.7               # the arm rests on the lower end stop when the drive is off
  encoder_offset_rad: 0.4        # incremental encoder: powered up 0.4 rad off; homing at start-up finds the stop
  theta_min_rad: -0.7
  theta_max_rad: 1.6
  gear_ratio: 13.0
  encoder_counts_per_rev: 3200
  patient:                       # the simulated patient: the paper's (Table III truth)
    j_h_kgm2: 0.0325
    g_h_nm: 2.6736
    label: paper (Table III truth implied by the RLS row)

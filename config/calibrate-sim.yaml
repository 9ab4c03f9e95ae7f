# rehab-hil: rehearse `hil calibrate` on the simulator, end to end, before the lab.
#   hil sim-drive --config config/calibrate-sim.yaml &          # the simulated EPOS4 + robot, nothing attached
#   hil calibrate --config config/calibrate-sim.yaml --out robot-sim.yaml
# (--lockstep is not a calibrate option: set loop.mode and sim.lockstep to lockstep/true for a
# deterministic run). The simulated robot (sim.robot) differs from the nominal one (robot:), as a
# real robot differs from its datasheet; calibrate must find sim.robot within its 95 % intervals.
# tests/test_calibrate.py runs this file in real time and in lockstep (parameters within 2 %).

bus:
  interface: udp_multicast       # cross-process on loopback (no kernel CAN needed); socketcan + vcan0 works too
  channel: 239.74.163.3          # a group of its own (the demo uses .2)
  bitrate_bps: 1000000

drive:
  driver: cia402
  profile: epos4
  node_id: 1
  gear_ratio: 13.0               # 13 x 0.1231 Nm/A: the sim's drive holds sim.robot.k_t / 13 in 0x3001:05
  counts_per_motor_rev: 3200
  master_heartbeat_period_s: 0.02
  drive_heartbeat_timeout_s: 1.0 # the drive quick-stops 1 s after calibrate dies (a loaded shared VM stalls a process for 0.5 s)
  reference: absolute            # the simulated drive declares an absolute encoder (sim.absolute_encoder)

robot:                           # NOMINAL robot: the datasheet values the feed-forward and the arm check start from
  j_kgm2: 0.1
  k_t_nm_per_a: 1.4
  b_nms_per_rad: 0.3925
  f_s_nm: 0.2966
  g_r_nm: 0.981

safety:                          # hil calibrate refuses without these four written out
  rom_min_rad: -0.7              # the rest angle: the arm lies on the lower end stop (sim.theta_min_rad) when off
  rom_max_rad: 1.3
  max_velocity_rad_s: 4.0
  max_current_a: 8.0
  rom_margin_rad: 0.15
  tpdo_timeout_s: 0.15           # no sample for 150 ms aborts (single late frames do not), as hil run's watchdog

loop:
  period_s: 0.001
  mode: realtime                 # realtime | lockstep (then also sim.lockstep: true)
  realtime:
    timer_slack_ns: 1

calibration:                     # hil.commissioning.identification.ExcitationConfig; shorter than the defaults (about 40 s)
  sweep_velocities_rad_s: [0.4, 1.2]
  gravity_velocity_rad_s: 0.25
  chirp_duration_s: 6.0

sim:                             # read by `hil sim-drive` only
  absolute_encoder: true         # reports the true angle, referenced from power-up (drive.reference: absolute)
  lockstep: false
  period_s: 0.001
  theta0_rad: -0.7               # at rest on the lower end stop
  theta_min_rad: -0.7
  theta_max_rad: 1.6
  gear_ratio: 13.0
  encoder_counts_per_rev: 3200
  current_noise_a: 0.01          # 10 mA of current measurement noise (1 sigma)
  robot:                         # the ACTUAL robot, which calibrate must find
    j_kgm2: 0.13
    k_t_nm_per_a: 1.6
    b_nms_per_rad: 0.5
    f_s_nm: 0.22
    g_r_nm: 1.3
  patient: null                  # nothing attached (J_H = 0, m_H g r_H = 0)

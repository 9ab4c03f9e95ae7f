# rehab-hil: the bus: and drive: sections for a CiA 402 drive of ANOTHER vendor (Elmo, Copley,
# Nanotec, Technosoft, Ingenia, ...). Copy them into your service config (config/epos4-can0.yaml is
# the full example) in place of the EPOS4's, and check with
#     hil doctor --config YOUR.yaml          (read-only: identity, mode 10, heartbeat)
# The generic profile (drivers/cia402/profiles.py) builds the cyclic layout from the drive's own
# EDS/DCF: current actual 0x6078 (per-mille of 0x6075 motor rated current) unless a vendor object
# is named, torque actual 0x6077 where the EDS has it (else current x the drive's torque constant
# 0x6076 / 0x6075), 0x6076 in mNm, encoder resolution 0x608F, gear 0x6091, current limit 0x6073.
# Every key below is explained in drivers/cia402/config.py; a simulated drive serving the shipped
# generic EDS runs the driver contract (tests/test_drive_contract.py, *-generic).

bus:
  interface: socketcan           # any python-can interface: socketcan (PEAK/Kvaser/candleLight/slcand on Linux), pcan, kvaser, ixxat, ...
  channel: can0
  bitrate_bps: 1000000
  # kwargs: {}                   # the interface's own can.Bus keyword arguments, passed through (docs/lab/can.md, "CAN adapters")

drive:
  driver: cia402
  profile: generic               # CiA 402 units and objects (epos4: maxon's)
  dcf_path: null                 # REPLACE with your drive's EDS from its vendor (null: the shipped generic CST EDS)
  node_id: 1
  gear_ratio: 13.0               # motor turns per joint turn (sign = direction); checked against 0x6091
  counts_per_motor_rev: null     # null: 0x608F increments / motor revolutions; else set it (after quadrature)
  expected_vendor_id: null       # null: the EDS's VendorNumber must be what 0x1018:01 reports
  expected_product_code: null    # null: the EDS's ProductNumber; any: any product of that vendor
  current_actual_object: null    # null: 0x6078; or a vendor object in amperes x current_actual_unit_a, e.g. '0x2F11:01'
  current_actual_unit_a: null    # A per unit of that vendor object (null: 0.001 = mA)
  velocity_unit: increments_per_s    # 0x606C unit when the EDS has no 0x60A9: rpm | increments_per_s (see the drive's manual)
  rated_torque_unit_nm: null     # Nm per unit of 0x6076 (null: 0.001 = mNm, the CiA 402 unit)
  master_heartbeat_period_s: 0.01
  drive_heartbeat_timeout_s: 0.05    # the drive quick-stops 50 ms after our heartbeat stops (docs/lab/safety.md, fault matrix)
  drive_producer_heartbeat_s: 0.1
  abort_connection_option: 3     # 0x6007: quick stop on heartbeat loss (the arm is held, not dropped)
  quick_stop_option: 6           # 0x605A: ramp, then stay in QUICK STOP ACTIVE (check your drive supports 6)
  max_current_a: null            # written to 0x6073 (per-mille of 0x6075) when set
  max_torque_nm: null
  vendor: generic                # EMCY texts of CiA 301/402
  reference: absolute            # the generic EDS has no homing objects: reference the drive its own way (its
                                 # manual) and declare it here; homing: the EPOS4's (docs/commissioning-homing.md)

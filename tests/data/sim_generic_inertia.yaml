# Simulated drive for the contract tests with the GENERIC CiA 402 profile: it serves
# drivers/data/generic-cia402-cst.eds (a second vendor's dictionary: current actual 0x6078 in
# per-mille of 0x6075, 0x6076 in mNm, encoder 0x608F, gear 0x6091, max current 0x6073, velocity in
# increments/s, no 0x30D1 or other manufacturer object) with other motor data than the EPOS4.
# Pure inertia as in sim_inertia.yaml: J_T = 0.1 + 0.0325 = 0.1325 kg m^2.
sim:
  profile: generic
  lockstep: true
  robot: {j_kgm2: 0.1, k_t_nm_per_a: 1.4, b_nms_per_rad: 0.0, f_s_nm: 0.0, g_r_nm: 0.0}
  patient: {j_h_kgm2: 0.0325, g_h_nm: 0.0, label: "contract test: no gravity"}
  nominal_current_a: 3.0         # 0x6075 = 3000 mA; 0x6076 = 3.0 x 1.4 / 13 = 0.323 Nm = 323 mNm
  current_limit_a: 6.0           # 0x6073 = 2000 per-mille
  encoder_counts_per_rev: 4096   # 0x608F:01 / 0x608F:02
  theta_min_rad: -6.0
  theta_max_rad: 6.0

# The paper's patient (Table III truth implied by the RLS row); not an anthropometric forearm
# (half the inertia Winter's tables give for its gravity term, see hil/core/anthropometry.py).
sim:
  patient:
    j_h_kgm2: 0.0325
    g_h_nm: 2.6736
    label: "paper (Table III truth implied by the RLS row)"

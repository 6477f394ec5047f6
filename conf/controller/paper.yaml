# The assist-as-needed path controller (paper Table I).
# The paper gives no dead band radius: 1° is our default.
dead_band_deg: 1.0
# c_cr in B = c_cr * sqrt(K)  (paper: 10)
critical_damping: 10.0
# Assistance saturates at u_max (paper: 40 Nm)
torque_limit_nm: 40.0
# The error rate in B·Δq̇ is the backward difference through a first-order low-pass at
# this cutoff (Hz; 0: unfiltered). The paper gives none; 8 Hz keeps the sampled 100 Hz
# loop stable up to K = 400 for the lightest limbs (docs/simulator.md, "Controller").
error_rate_cutoff_hz: 8.0
# K0, the baseline stiffness of validation (paper: 200 Nm/rad)
baseline_stiffness: 200.0

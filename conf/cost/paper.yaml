# Eq. 1: w1/J1*mean(u'u) + w2/J2*mean(dq'dq) + w3/J3*sum(K), as printed.
w_effort: 3.0
w_tracking: 1.0
w_stiffness: 0.1
j_effort_nm: 40.0
j_tracking_deg: 2.0
j_stiffness_nm_per_rad: 400.0
# squared: mean(u'u)/J1^2 and mean(dq'dq)/J2^2, the reading under which the scales make
# "the magnitude of the costs comparable" (paper, Sec. II) and the simulator is
# calibrated (docs/simulator.md); as_printed: over the unsquared J, as Eq. 1 prints it.
normalisation: squared
# trained: effort and tracking of the trained leg (the participant tracks with it);
# both: of both legs. The stiffness term always sums all four joints, as printed.
legs: trained

# The simulator: a virtual participant walking in a simulated exoskeleton.
name: sim
driver: sim
rate_hz: 100
limits:
  max_stiffness: 400.0   # Nm/rad
  max_torque_nm: 40.0
options:
  block_s: 1.0           # samples are delivered (and recorded) in blocks of this length
  # The steps in which the device measures the pose and applies the torque: those of the
  # exo_h3 bus (devices/exo_h3.dbc), so that a rehearsal here gives the samples of the
  # same study on device=exo_h3 in lock-step. 0 and 0: exact (docs/simulator.md).
  angle_resolution_rad: 0.0001
  torque_resolution_nm: 0.01

# Participant S3. Anything a lab records per participant may be added under notes.
id: S3
trained_leg: left
# Constant stiffness of the untrained leg's hip and knee, Nm/rad (paper: 50).
untrained_stiffness: 50.0
# The virtual person the simulator plays for this id (ignored by real devices).
seed: 1003
# The simulator's human model (docs/simulator.md): tracking (default) | guidance.
model: tracking
age: null
mass_kg: null
height_m: null
sex: null
notes: ""

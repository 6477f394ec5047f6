# A virtual participant for simulated populations: the seed picks the person the
# simulator plays, and names the data folder (seed 7 → participant V7). No file per person:
#   hilo-protocol --multirun hydra/launcher=joblib +participant=virtual \
#       'participant.seed=range(1,51)' day=all            # V1 … V50, every local core
# (docs/scale-out.md). Shipped participants S1–S6 are seeds 1001–1006.
id: V${participant.seed}
trained_leg: right
# Constant stiffness of the untrained leg's hip and knee, Nm/rad (paper: 50).
untrained_stiffness: 50.0
# The virtual person the simulator plays (participant.seed=N on the command line).
seed: 1
# The simulator's human model (docs/simulator.md): tracking (default) | guidance.
model: tracking
age: null
mass_kg: null
height_m: null
sex: null
notes: "virtual participant (simulator)"

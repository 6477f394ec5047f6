# hilo-protocol: the primary config. Groups and their options:
#   participant/  (required: +participant=ID)   path/   controller/   cost/   optimizer/
#   protocol/     (study timelines, shipped in protocols/)   device/ (profiles, in devices/)
defaults:
  - path: normative
  - controller: paper
  - cost: paper
  - optimizer: paper
  - protocol: paper
  - device: sim
  - _self_
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

# Which day of the study to run (1-based). Day N continues day N-1's optimiser.
# day=all: every remaining day in order, in one process (multiruns, docs/scale-out.md).
day: 1
# Root of all data: <data_dir>/<study>/<participant>/ . Relative to the working directory.
data_dir: ${oc.env:HILO_DATA_DIR,data}
# Pace the simulator at wall-clock speed (for rehearsals with the console).
realtime: false
# run: execute the day.  plan: print the day's timeline and what a resume would do.
mode: run
# auto | rich | plain
console: auto
# Resume even though the configuration changed the optimisation (journaled).
accept_config_change: false
# Record every sample to recordings/*.mcap (~65 MB a participant-day of the paper
# protocol). record=false for large rehearsals: the journal and trials.csv still hold
# every trial, its cost and the optimiser (docs/rehearse.md).
record: true
# The participant's live feedback page (docs/feedback.md). Off unless asked for:
#   hilo-protocol +participant=S1 realtime=true feedback.enabled=true  → open the URL it logs
feedback:
  enabled: false
  host: 127.0.0.1        # loopback (this PC only); 0.0.0.0 for any machine on the lab's network
  port: 8765             # 0: any free port
  leg: trained           # trained | left | right: the leg drawn and scored
  show_score: true       # show the performance score (time inside the dead band, %)
  rate_hz: 30            # updates a second sent to the page
# The session on Lab Streaming Layer, for LabRecorder beside EMG, motion capture, ...
# (docs/lsl.md; needs pip install "hilo-protocol[lsl]"):
#   hilo-protocol +participant=S1 realtime=true lsl.enabled=true lsl.samples=true
lsl:
  enabled: false         # a marker stream of every journal event
  samples: false         # and a stream of the joint samples at the device rate
  wait_s: 0              # at start, wait up to this long for a recorder on each stream

hydra:
  run:
    dir: .
  # --multirun: one folder per sweep, one subfolder per job (its log and result.json); the
  # data go to data_dir as for single runs (docs/scale-out.md).
  sweep:
    dir: ${oc.env:HILO_SWEEP_DIR,multirun}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false
  # Lists the failed jobs of a multirun and sets its exit code.
  callbacks:
    hilo_protocol:
      _target_: hilo_protocol.cli.MultirunReport

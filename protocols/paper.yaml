# The paper's two-day HILO protocol (Christou et al.). Every number is editable.
# Choices where the paper is silent are marked "(ours)".
# Bounds (docs/config.md): a trial (and the familiarisation walk) is at most 3600 s and
# keeps at least 2 samples after discard_s at device.rate_hz; a break is 0 to 86400 s.
name: hilo-gait-training
days: 2
# The parts of every day, in order.
sequence: [familiarisation, optimisation, validation, final]
familiarisation:
  # "Prior to optimisation, a training period was included": we repeat it each day (ours).
  days: [1, 2]
  duration_s: 300        # (ours)
  condition: baseline    # walk with K0 to learn the task and the feedback (ours)
  break_after_s: 120     # (ours)
optimisation:
  bouts_per_day: 5       # 5 generations a day, 10 over two days
  trial_s: 60            # a new stiffness every minute
  discard_s: 15          # the first 15 s of each trial are discarded
  break_s: 300           # a 5-minute break after each 7-minute bout
validation:
  rounds: 3              # three rounds of ...
  trial_s: 180           # ... 3-minute trials
  discard_s: 15          # (ours: as in optimisation)
  conditions: [no_assistance, baseline, best, last_mean]
  randomise: true        # a new random order each round, seeded by study, participant, day
  break_between_rounds_s: 300   # (ours)
final:
  condition: no_assistance      # "Lastly, a trial with no assistance was carried out."
  trial_s: 180                  # (ours)
  discard_s: 15                 # (ours)
# Where the operator's console asks "participant ready? Enter to start ..." (any of
# familiarisation, bout, validation, final). Without a terminal prompts continue at once.
prompts: [familiarisation, bout, validation, final]
# Ask the operator to accept (a) or reject (r) each trial when it ends; a rejected trial
# is journaled as such and re-run with the same candidate.
review: false

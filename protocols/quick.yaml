# A short rehearsal of the paper's protocol: same structure, shorter trials and bouts.
# Bounds as in paper.yaml: trials ≤ 3600 s with ≥ 2 samples after discard_s, breaks ≤ 86400 s.
name: quick
days: 2
sequence: [familiarisation, optimisation, validation, final]
familiarisation: {days: [1], duration_s: 30, condition: baseline, break_after_s: 10}
optimisation: {bouts_per_day: 2, trial_s: 20, discard_s: 5, break_s: 30}
validation:
  rounds: 1
  trial_s: 20
  discard_s: 5
  conditions: [no_assistance, baseline, best, last_mean]
  randomise: true
  break_between_rounds_s: 0
final: {condition: no_assistance, trial_s: 20, discard_s: 5}
# The console asks before each bout; without a terminal prompts continue at once.
prompts: [bout]
review: false

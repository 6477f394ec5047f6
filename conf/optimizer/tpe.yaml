# Optuna's multivariate TPE (a peer of CMA-ES): 7 trials a bout, the first 7 uniformly random.
name: tpe
popsize: 7
startup_trials: 7
mean0: [200.0, 200.0]
lower: [0.0, 0.0]
upper: [400.0, 400.0]
